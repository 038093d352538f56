//! `ddlmvs fuse`: depth maps of a scene into one coloured point cloud (SPEC 6),
//! plus the kept-pixel mask of each view as `<mask dir>/{id:08}_final.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::error::{Error, Result};
use crate::fusion::load::DepthDir;
use crate::fusion::ply::write_ply;
use crate::fusion::{DepthView, Fuser, FusionParams, PointCloud};
use crate::gpu::Gpu;
use crate::io::image::write_gray_png_atomic;
use crate::io::scene::Scene;

#[derive(clap::Args, Debug)]
pub struct FuseArgs {
    /// Scene folder in the MVSNet layout (images/, cams/, pair.txt).
    pub scene: PathBuf,
    /// Folder with depth_est/{id:08}.pfm and confidence/{id:08}.pfm (what `infer` writes).
    #[arg(long)]
    pub depths: PathBuf,
    /// Output point cloud (binary little-endian PLY).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub thresholds: FuseThresholds,
    /// Where the per-view masks go (default: `mask/` next to the PLY).
    #[arg(long)]
    pub mask_dir: Option<PathBuf>,
    /// Fuse non-finite depth / confidence values as invalid pixels (reported) instead of refusing the file.
    #[arg(long)]
    pub nonfinite_as_invalid: bool,
}

#[derive(clap::Args, Debug, Clone, Copy)]
pub struct FuseThresholds {
    /// Photometric threshold: keep pixels with confidence > this.
    #[arg(long, default_value_t = 0.5)]
    pub photo: f32,
    /// Minimum number of geometrically consistent source views.
    #[arg(long, default_value_t = 3)]
    pub geo_views: u32,
    /// Re-projection error threshold in pixels.
    #[arg(long, default_value_t = 1.0)]
    pub geo_pixel: f32,
    /// Relative depth error threshold.
    #[arg(long, default_value_t = 0.01)]
    pub geo_depth: f32,
}

impl From<FuseThresholds> for FusionParams {
    fn from(t: FuseThresholds) -> Self {
        FusionParams {
            photo: t.photo,
            geo_views: t.geo_views,
            geo_pixel: t.geo_pixel,
            geo_depth: t.geo_depth,
        }
    }
}

/// What a fusion run did.
#[derive(Debug, Default)]
pub struct FuseSummary {
    pub views: usize,
    pub skipped_no_sources: usize,
    pub points: usize,
    pub seconds: f64,
    pub nonfinite_values: usize,
}

impl std::fmt::Display for FuseSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} points from {} views in {:.2} s",
            self.points, self.views, self.seconds
        )?;
        if self.skipped_no_sources > 0 {
            write!(
                f,
                "; {} views without source views skipped",
                self.skipped_no_sources
            )?;
        }
        if self.nonfinite_values > 0 {
            write!(
                f,
                "; {} non-finite depth/confidence values treated as invalid",
                self.nonfinite_values
            )?;
        }
        Ok(())
    }
}

/// Fuses every reference view of `scene` (pair.txt order) from the depth maps in
/// `depths`, returning the cloud; masks are written to `mask_dir` when given.
pub fn fuse_scene(
    fuser: &Fuser,
    scene: &Scene,
    depths: &Path,
    mask_dir: Option<&Path>,
    nonfinite_as_invalid: bool,
    progress: bool,
) -> Result<(PointCloud, FuseSummary)> {
    if let Some(m) = mask_dir {
        std::fs::create_dir_all(m).map_err(|e| Error::io(m, e))?;
    }
    let mut dir = DepthDir::new(scene, depths);
    dir.nonfinite_as_invalid = nonfinite_as_invalid;
    let todo: Vec<&(u32, Vec<u32>)> = scene.pairs.iter().filter(|(_, s)| !s.is_empty()).collect();
    let mut summary = FuseSummary {
        skipped_no_sources: scene.pairs.len() - todo.len(),
        ..Default::default()
    };
    let bar = if progress {
        ProgressBar::new(todo.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} views  {msg}",
        )
        .unwrap(),
    );
    let t0 = Instant::now();
    let mut cloud = PointCloud::default();
    for (r, srcs) in todo {
        bar.set_message(format!("view {r}"));
        let reference = dir.reference(*r)?;
        let sources = srcs
            .iter()
            .map(|s| dir.source(*s))
            .collect::<Result<Vec<_>>>()?;
        let refs: Vec<&DepthView> = sources.iter().map(|v| &**v).collect();
        let mut vc = fuser.fuse_view(&reference, &refs)?;
        summary.nonfinite_values += vc.nonfinite_depth + vc.nonfinite_confidence;
        if let Some(m) = mask_dir {
            write_gray_png_atomic(
                &m.join(format!("{r:08}_final.png")),
                vc.width,
                vc.height,
                &vc.mask,
            )?;
        }
        cloud.append(&mut vc);
        summary.views += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    summary.points = cloud.len();
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok((cloud, summary))
}

/// The mask folder used when none is given: `mask/` next to the PLY.
pub fn default_mask_dir(ply: &Path) -> PathBuf {
    ply.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .join("mask")
}

/// Fuses and writes the PLY; returns the summary.
pub fn fuse_to_file(
    gpu: std::sync::Arc<Gpu>,
    scene: &Scene,
    depths: &Path,
    out: &Path,
    params: FusionParams,
    mask_dir: Option<&Path>,
    nonfinite_as_invalid: bool,
) -> Result<FuseSummary> {
    let fuser = Fuser::new(gpu, params)?;
    let masks = mask_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| default_mask_dir(out));
    let (cloud, mut summary) = fuse_scene(
        &fuser,
        scene,
        depths,
        Some(&masks),
        nonfinite_as_invalid,
        true,
    )?;
    let t = Instant::now();
    write_ply(out, &cloud)?;
    summary.seconds += t.elapsed().as_secs_f64();
    Ok(summary)
}

pub fn run(a: &FuseArgs) -> Result<()> {
    let scene = Scene::open(&a.scene)?;
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let s = fuse_to_file(
        gpu,
        &scene,
        &a.depths,
        &a.out,
        a.thresholds.into(),
        a.mask_dir.as_deref(),
        a.nonfinite_as_invalid,
    )?;
    eprintln!("{s}; wrote {}", a.out.display());
    Ok(())
}
