//! Multi-view agreement of depth maps, the measure for scenes without ground truth
//! (issue 18, on the temple): the share of a view's pixels whose depth at least
//! [`AgreementParams::min_others`] other views' depth maps confirm.
//!
//! "Confirm" is the fusion's geometric check (SPEC 6, [`crate::fusion`]): the pixel's
//! depth, sent into a source view and back with that view's depth, lands within
//! [`AgreementParams::pixel`] px of where it started and within
//! [`AgreementParams::depth`] of its own depth (relative). The sources tried are the
//! view's `pair.txt` sources that have depth maps; confidence is not consulted, so the
//! measure scores the depth alone. The denominator is every pixel of the view: a
//! pixel without depth does not agree.

use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::fusion::load::DepthDir;
use crate::fusion::{DepthView, Fuser, FusionParams};
use crate::gpu::Gpu;
use crate::io::scene::Scene;

/// Thresholds of the agreement measure.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgreementParams {
    /// Other views that must confirm a pixel.
    pub min_others: u32,
    /// Round-trip reprojection error threshold in pixels (strict).
    pub pixel: f32,
    /// Relative depth difference threshold (strict).
    pub depth: f32,
}

impl Default for AgreementParams {
    /// Two other views within 1 px and 1 % (issue 18's measure; the fusion's thresholds).
    fn default() -> Self {
        AgreementParams {
            min_others: 2,
            pixel: 1.0,
            depth: 0.01,
        }
    }
}

impl AgreementParams {
    fn fusion(&self) -> Result<FusionParams> {
        if self.min_others == 0 {
            return Err(Error::Invalid("--agreement 0: at least one other view must confirm a pixel".into()));
        }
        let p = FusionParams {
            // every confidence is >= 0, so no pixel fails the photometric check
            photo: -1.0,
            geo_views: self.min_others,
            geo_pixel: self.pixel,
            geo_depth: self.depth,
        };
        p.validate()?;
        Ok(p)
    }
}

/// One reference view's result.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewAgreement {
    pub id: u32,
    /// Sources with depth maps that were tried.
    pub sources: usize,
    pub pixels: usize,
    pub agreeing: usize,
}

impl ViewAgreement {
    pub fn share(&self) -> f64 {
        self.agreeing as f64 / self.pixels.max(1) as f64
    }
}

/// Every view's agreement, in `pair.txt` order; views without a depth map, or with
/// fewer sources with maps than `min_others`, are left out.
pub fn view_agreement(gpu: Option<Arc<Gpu>>, scene: &Scene, depths: &Path, p: &AgreementParams) -> Result<Vec<ViewAgreement>> {
    let fusion = p.fusion()?;
    let fuser = match gpu {
        Some(g) => Fuser::new(g, fusion)?,
        None => Fuser::cpu(fusion)?,
    };
    let mut dir = DepthDir::new(scene, depths);
    let mut out = Vec::new();
    for (r, srcs) in &scene.pairs {
        let with_maps: Vec<u32> = srcs.iter().copied().filter(|s| dir.depth_path(*s).is_file()).collect();
        if !dir.depth_path(*r).is_file() || with_maps.len() < p.min_others as usize {
            continue;
        }
        let held = with_maps.iter().map(|s| dir.source(*s)).collect::<Result<Vec<_>>>()?;
        let sources: Vec<&DepthView> = held.iter().map(|v| &**v).collect();
        let kept = fuser.fuse_view(&dir.reference(*r)?, &sources)?;
        out.push(ViewAgreement {
            id: *r,
            sources: sources.len(),
            pixels: kept.stats.pixels,
            agreeing: kept.stats.kept,
        });
    }
    if out.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no view has a depth map and at least {} sources with depth maps (run `ddlmvs infer` on more views, or lower --agreement N)",
            depths.display(),
            p.min_others
        )));
    }
    Ok(out)
}

/// Pixels of all views pooled: agreeing / all.
pub fn pooled_share(views: &[ViewAgreement]) -> f64 {
    let agreeing: usize = views.iter().map(|v| v.agreeing).sum();
    let pixels: usize = views.iter().map(|v| v.pixels).sum();
    agreeing as f64 / pixels.max(1) as f64
}

/// The per-view table of one or two predictions (`names` label them) and the pooled shares.
pub fn agreement_table(names: &[&str], runs: &[Vec<ViewAgreement>]) -> String {
    use std::fmt::Write;
    let mut t = String::new();
    let head: Vec<String> = names.iter().map(|n| format!("{n:>12}")).collect();
    writeln!(
        t,
        "{:>8} {:>7} {}{}",
        "view",
        "sources",
        head.join(" "),
        if runs.len() == 2 { "      B - A" } else { "" }
    )
    .unwrap();
    for (i, v) in runs[0].iter().enumerate() {
        let shares: Vec<Option<f64>> = runs
            .iter()
            .map(|r| r.iter().find(|w| w.id == v.id).map(ViewAgreement::share))
            .collect();
        let cells: Vec<String> = shares
            .iter()
            .map(|s| s.map_or(format!("{:>12}", "-"), |s| format!("{:>11.1}%", 100.0 * s)))
            .collect();
        let diff = match shares.as_slice() {
            [Some(a), Some(b)] => format!("  {:>+8.1} pt", 100.0 * (b - a)),
            _ => String::new(),
        };
        writeln!(t, "{:>8} {:>7} {}{diff}", runs[0][i].id, v.sources, cells.join(" ")).unwrap();
    }
    let pooled: Vec<f64> = runs.iter().map(|r| pooled_share(r)).collect();
    let cells: Vec<String> = pooled.iter().map(|s| format!("{:>11.1}%", 100.0 * s)).collect();
    let diff = if pooled.len() == 2 {
        format!("  {:>+8.1} pt", 100.0 * (pooled[1] - pooled[0]))
    } else {
        String::new()
    };
    writeln!(t, "{:>8} {:>7} {}{diff}", "pooled", "", cells.join(" ")).unwrap();
    t
}
