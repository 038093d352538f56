//! Pseudo ground truth for scenes without any (issue 18): a user adapts the DDL head to
//! their own kind of photographs by training on the backbone's depths that several views
//! agree on.
//!
//! For each reference view with a depth map, the fusion's photometric and geometric checks
//! ([`crate::fusion`], SPEC 6) against its `pair.txt` sources that also have depth maps: a
//! pixel gets pseudo ground truth where its confidence exceeds [`PseudoParams::photo`] and at
//! least `min_views − 1` sources agree (reprojection under `geo_pixel` px, relative depth
//! difference under `geo_depth`), so at least `min_views` views in all. Its depth is the mean
//! of the agreeing depths ([`consensus_depth`]). The output is a scene in the MVSNet layout
//! that `ddlmvs train --real` takes: `images/` (links), `cams/`, `pair.txt`,
//! `depth_gt/{id:08}.pfm` (0 where there is none) and `mask/{id:08}.png` (255 where there is).

use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::fusion::load::DepthDir;
use crate::fusion::{DepthView, Fuser, FusionParams, consensus_depth};
use crate::gpu::Gpu;
use crate::io::image::write_gray_png_atomic;
use crate::io::pfm::write_pfm;
use crate::io::scene::Scene;

/// Thresholds of the pseudo ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PseudoParams {
    /// Views that must agree on a pixel, the reference included (at least 2).
    pub min_views: u32,
    /// Photometric confidence a pixel needs (strictly above).
    pub photo: f32,
    /// Reprojection error threshold in pixels.
    pub geo_pixel: f32,
    /// Relative depth difference threshold.
    pub geo_depth: f32,
}

impl Default for PseudoParams {
    /// Three views agreeing within 1 px and 1 % (PatchmatchNet's fusion thresholds on DTU).
    fn default() -> Self {
        PseudoParams {
            min_views: 3,
            photo: 0.5,
            geo_pixel: 1.0,
            geo_depth: 0.01,
        }
    }
}

impl PseudoParams {
    fn fusion(&self) -> Result<FusionParams> {
        if self.min_views < 2 {
            return Err(Error::Invalid(format!(
                "--min-views {}: pseudo ground truth needs at least 2 views agreeing",
                self.min_views
            )));
        }
        let p = FusionParams {
            photo: self.photo,
            geo_views: self.min_views - 1,
            geo_pixel: self.geo_pixel,
            geo_depth: self.geo_depth,
        };
        p.validate()?;
        Ok(p)
    }
}

/// What [`write_pseudo_ground_truth`] wrote: per view, its id and the share of its pixels
/// with pseudo ground truth.
#[derive(Clone, Debug, Default)]
pub struct PseudoSummary {
    pub views: Vec<(u32, f64)>,
}

impl std::fmt::Display for PseudoSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mean = self.views.iter().map(|v| v.1).sum::<f64>() / self.views.len().max(1) as f64;
        write!(
            f,
            "pseudo ground truth for {} views, {:.1} % of their pixels on average",
            self.views.len(),
            100.0 * mean
        )
    }
}

/// Writes the pseudo-ground-truth scene of `scene` (depth maps in `depths`, as `infer`
/// writes them) into `out`. Views without a depth map, or with no source that has one, get
/// no ground truth and stay sources.
/// The checks run on `gpu` where given, else on the host.
pub fn write_pseudo_ground_truth(
    gpu: Option<Arc<Gpu>>,
    scene: &Scene,
    depths: &Path,
    out: &Path,
    params: &PseudoParams,
) -> Result<PseudoSummary> {
    let fusion = params.fusion()?;
    let fuser = match gpu {
        Some(g) => Fuser::new(g, fusion)?,
        None => Fuser::cpu(fusion)?,
    };
    for sub in ["images", "cams", "depth_gt", "mask"] {
        std::fs::create_dir_all(out.join(sub)).map_err(|e| Error::io(out.join(sub), e))?;
    }
    let mut dir = DepthDir::new(scene, depths);
    let mut summary = PseudoSummary::default();
    for v in &scene.views {
        let ext = v
            .image_path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("png")
            .to_ascii_lowercase();
        if ext != "png" && ext != "jpg" {
            return Err(Error::format(&v.image_path, None, "the MVSNet layout takes .png or .jpg images"));
        }
        crate::io::colmap::dense::link_or_copy(&v.image_path, &out.join("images").join(format!("{:08}.{ext}", v.id)))?;
        let cam = crate::synth::cam_text(&v.camera);
        crate::io::atomic::write_atomic(&out.join("cams").join(format!("{:08}_cam.txt", v.id)), cam.as_bytes())?;
    }
    for (r, srcs) in &scene.pairs {
        if !dir.depth_path(*r).is_file() {
            continue;
        }
        let with_maps: Vec<u32> = srcs.iter().copied().filter(|s| dir.depth_path(*s).is_file()).collect();
        let held = with_maps.iter().map(|s| dir.source(*s)).collect::<Result<Vec<_>>>()?;
        if held.is_empty() {
            continue;
        }
        let reference = dir.reference(*r)?;
        let (iw, ih) = image::image_dimensions(scene.view(*r).map(|v| v.image_path.clone()).unwrap_or_default())
            .map_err(|e| Error::Invalid(format!("view {r}: {e}")))?;
        if (reference.width, reference.height) != (iw as usize, ih as usize) {
            return Err(Error::Invalid(format!(
                "{}: the depth map is {}x{} but its image is {iw}x{ih}; pseudo ground truth needs full-size depth maps (run infer without --max-dim)",
                reference.name, reference.width, reference.height
            )));
        }
        let refs: Vec<&DepthView> = held.iter().map(|v| &**v).collect();
        let kept = fuser.fuse_view(&reference, &refs)?;
        let depth = consensus_depth(&reference, &refs, &fusion)?;
        let gt: Vec<f32> = depth.iter().zip(&kept.mask).map(|(d, m)| if *m != 0 { *d } else { 0.0 }).collect();
        write_pfm(
            &out.join("depth_gt").join(format!("{r:08}.pfm")),
            reference.width,
            reference.height,
            &gt,
        )?;
        write_gray_png_atomic(
            &out.join("mask").join(format!("{r:08}.png")),
            reference.width,
            reference.height,
            &kept.mask,
        )?;
        summary.views.push((*r, kept.stats.kept_share()));
    }
    let pairs = crate::io::pair::pair_text(&crate::io::pair::unit_scores(&scene.pairs), None);
    crate::io::atomic::write_atomic(&out.join("pair.txt"), pairs.as_bytes())?;
    Ok(summary)
}
