//! `fuse --merge`: the scene's depth maps merged COLMAP's way ([`crate::fusion::merge`]), one
//! point per chain of consistent pixels, with the thresholds of `fuse` (`--photo` masks the
//! depth first; a point needs `--geo-views` + 1 pixels) and, with `--normals` or
//! `--max-normal-error`, the normals of the scene's depth in 3-D
//! ([`crate::fusion::voxel_normals`]).

use std::path::Path;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::fuse::{FuseOptions, FuseSummary, FusedScene};
use crate::error::{Error, Result};
use crate::fusion::load::DepthDir;
use crate::fusion::matrices::CameraF64;
use crate::fusion::merge::{MergeParams, MergeView, merge_stats, merge_views};
use crate::fusion::voxel_normals::SceneNormals;
use crate::fusion::{DepthView, FusionParams};
use crate::io::image::write_gray_png_atomic;
use crate::io::scene::Scene;

/// The views' indices that overlap each reference of `todo`: its sources and the
/// references that list it, both ways.
fn overlaps(todo: &[(u32, Vec<u32>)]) -> Vec<Vec<usize>> {
    let index = |id: u32| todo.iter().position(|(r, _)| *r == id);
    let mut out = vec![Vec::new(); todo.len()];
    for (i, (_, srcs)) in todo.iter().enumerate() {
        for j in srcs.iter().filter_map(|&s| index(s)).filter(|&j| j != i) {
            for (a, b) in [(i, j), (j, i)] {
                if !out[a].contains(&b) {
                    out[a].push(b);
                }
            }
        }
    }
    out
}

/// A reference view for merging: depth zeroed where it is unusable or `confidence <= photo`,
/// and the counts of those two (no depth, low confidence).
fn merge_view(v: DepthView, photo: f32, normals: Option<Vec<[f32; 3]>>, overlap: Vec<usize>) -> Result<(MergeView, usize, usize)> {
    let (mut no_depth, mut low) = (0, 0);
    let depth = v
        .depth
        .iter()
        .zip(&v.confidence)
        .map(|(&d, &c)| {
            if !(d.is_finite() && d > 0.0) {
                no_depth += 1;
                0.0
            } else if c.is_nan() || c <= photo {
                low += 1;
                0.0
            } else {
                d
            }
        })
        .collect();
    let mv = MergeView {
        camera: CameraF64::new(&v.camera, &v.name)?,
        width: v.width,
        height: v.height,
        depth,
        colors: v.colors,
        normals,
        overlap,
    };
    Ok((mv, no_depth, low))
}

/// Fuses the scene's reference views (those with sources in pair.txt) by merging; every
/// view is held on the host at once (about 20 bytes per pixel, 32 with normals).
pub fn fuse_scene_merged(scene: &Scene, depths: &Path, params: &FusionParams, opts: FuseOptions<'_>) -> Result<FusedScene> {
    params.validate()?;
    let max_normal_deg = opts.merge.max_normal_error;
    if let Some(d) = max_normal_deg
        && !(d.is_finite() && d >= 0.0)
    {
        return Err(Error::Invalid(format!(
            "--max-normal-error must be a finite angle >= 0 degrees, got {d}"
        )));
    }
    let t0 = Instant::now();
    let todo: Vec<(u32, Vec<u32>)> = scene.pairs.iter().filter(|(_, s)| !s.is_empty()).cloned().collect();
    let mut dir = DepthDir::new(scene, depths);
    dir.nonfinite_as_invalid = opts.nonfinite_as_invalid;
    let want_normals = opts.normals || max_normal_deg.is_some();
    let scene_normals = if want_normals {
        Some(SceneNormals::build(&mut dir, &todo, params.photo)?)
    } else {
        None
    };
    let mut views = Vec::with_capacity(todo.len());
    let mut counts = Vec::with_capacity(todo.len());
    for ((r, _), overlap) in todo.iter().zip(overlaps(&todo)) {
        let v = SceneNormals::reference_of(scene_normals.as_ref(), &mut dir, *r)?;
        let normals = scene_normals.as_ref().and_then(|sn| sn.world(*r));
        let (mv, no_depth, low) = merge_view(v, params.photo, normals, overlap)?;
        counts.push((no_depth, low));
        views.push(mv);
    }
    drop(scene_normals);
    let bar = if opts.progress {
        ProgressBar::new(views.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} seed views").unwrap());
    let mp = MergeParams {
        min_pixels: params.geo_views as usize + 1,
        geo_pixel: params.geo_pixel,
        geo_depth: params.geo_depth,
        max_normal_deg,
        ..Default::default()
    };
    let merged = merge_views(&views, &mp, |_| bar.inc(1));
    bar.finish_and_clear();
    let mut summary = FuseSummary {
        skipped_no_sources: scene.pairs.len() - todo.len(),
        views: views.len(),
        points: merged.cloud.len(),
        ..Default::default()
    };
    if let Some(m) = opts.mask_dir {
        std::fs::create_dir_all(m).map_err(|e| Error::io(m, e))?;
    }
    for (((r, _), v), (mask, (no_depth, low))) in todo.iter().zip(&views).zip(merged.masks.iter().zip(counts)) {
        let name = scene.view(*r).map(|v| v.name.clone()).unwrap_or_else(|| format!("{r:08}"));
        if let Some(m) = opts.mask_dir {
            write_gray_png_atomic(&m.join(format!("{name}_final.png")), v.width, v.height, mask)?;
        }
        summary.per_view.push((name, merge_stats(mask.len(), no_depth, low, mask)));
    }
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(FusedScene {
        cloud: merged.cloud,
        normals: if opts.normals { merged.normals } else { None },
        summary,
    })
}
