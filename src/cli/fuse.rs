//! `ddlmvs fuse`: depth maps of a scene into one coloured point cloud (SPEC 6),
//! plus the kept-pixel mask of each view as `<mask dir>/{name}_final.png` (`{name}`:
//! `{id:08}` for an MVSNet scene, the image's stem for a COLMAP workspace); with
//! `--normals`, a unit normal per point in the PLY.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::error::{Error, Result};
use crate::fusion::load::DepthDir;
use crate::fusion::ply::write_ply_normals;
use crate::fusion::voxel_normals::SceneNormals;
use crate::fusion::{DepthView, FilterStats, Fuser, FusionParams, PointCloud};
use crate::gpu::Gpu;
use crate::io::image::write_gray_png_atomic;
use crate::io::scene::Scene;

#[derive(clap::Args, Debug)]
pub struct FuseArgs {
    /// Scene folder: the MVSNet layout (images/, cams/, pair.txt), a COLMAP workspace (images/, sparse/) or a transforms.json folder; missing depth ranges and pairs are derived.
    pub scene: PathBuf,
    /// Folder with depth_est/{name}.pfm and confidence/{name}.pfm (what `infer` writes).
    #[arg(long)]
    pub depths: PathBuf,
    /// Output point cloud (binary little-endian PLY).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub thresholds: FuseThresholds,
    #[command(flatten)]
    pub merge: MergeArgs,
    /// Where the per-view masks go (default: `mask/` next to the PLY).
    #[arg(long)]
    pub mask_dir: Option<PathBuf>,
    /// Fuse non-finite depth / confidence values as invalid pixels (reported) instead of refusing the file.
    #[arg(long)]
    pub nonfinite_as_invalid: bool,
    /// Also write a unit normal per point (`nx ny nz`), in world coordinates, facing the camera
    /// of the view the point came from: the plane of the scene's depth in 3-D around the point
    /// (every view's depth averaged with its agreeing sources, in one voxel grid), the normals
    /// `infer --format colmap` writes.
    #[arg(long)]
    pub normals: bool,
    /// Also draw the cloud as a PNG: seen by the first reference view's camera turned by
    /// --preview-yaw degrees about the cloud's median point.
    #[arg(long, value_name = "FILE.png")]
    pub preview: Option<PathBuf>,
    /// Turn of the preview camera about its vertical axis, in degrees.
    #[arg(long, default_value_t = 25.0)]
    pub preview_yaw: f32,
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

/// How points are made: one per confirmed reference pixel (PatchmatchNet's fusion, the
/// default) or one per chain of consistent pixels across the views (COLMAP's).
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct MergeArgs {
    /// Merge each chain of consistent pixels across the views into one point, as COLMAP's
    /// `stereo_fusion` does (a point needs --geo-views + 1 pixels; the seed's reprojection and
    /// depth errors are checked inclusively against --geo-pixel and --geo-depth), instead of
    /// one point per reference pixel that enough sources confirm. Use it to compare with
    /// COLMAP's point counts, or for a cloud without a copy of each surface per view.
    #[arg(long)]
    pub merge: bool,
    /// With --merge: a pixel joins a point only if its normal (from the scene's depth in 3-D,
    /// as `infer --format colmap` writes them) is within this many degrees of the seed's.
    /// COLMAP's default is 10. Off by default.
    #[arg(long, requires = "merge", value_name = "DEGREES")]
    pub max_normal_error: Option<f32>,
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
    /// Per fused view: its name and where its pixels went.
    pub per_view: Vec<(String, FilterStats)>,
}

impl FuseSummary {
    /// One line per view with the share each filter removed, then a warning for each
    /// view that keeps under 5 % of its pixels, naming the threshold to change.
    pub fn filter_report(&self, params: &FusionParams) -> String {
        let width = self.per_view.iter().map(|(n, _)| n.len()).max().unwrap_or(4).max(4);
        let mut out = format!("{:width$}  pixels removed by each filter (in this order) and kept\n", "view");
        for (name, st) in &self.per_view {
            out += &format!("{name:width$}  {st}\n");
        }
        for (name, st) in &self.per_view {
            if let Some(a) = st.advice(params) {
                out += &format!("warning: view {name} {a}\n");
            }
        }
        out
    }
}

impl std::fmt::Display for FuseSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} points from {} views in {:.2} s", self.points, self.views, self.seconds)?;
        if self.skipped_no_sources > 0 {
            write!(f, "; {} views without source views skipped", self.skipped_no_sources)?;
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
    let opts = FuseOptions {
        mask_dir,
        nonfinite_as_invalid,
        progress,
        ..Default::default()
    };
    let fused = fuse_scene_normals(fuser, scene, depths, opts)?;
    Ok((fused.cloud, fused.summary))
}

/// A fused cloud, its per-point normals (when asked for) and the run's summary.
pub struct FusedScene {
    pub cloud: PointCloud,
    /// One normal per point of `cloud`, when asked for.
    pub normals: Option<Vec<[f32; 3]>>,
    pub summary: FuseSummary,
}

/// How [`fuse_scene_normals`] reads the depth maps and what it writes and returns
/// besides the cloud.
#[derive(Clone, Copy, Debug, Default)]
pub struct FuseOptions<'a> {
    /// Where each view's `{name}_final.png` mask is written (none when `None`).
    pub mask_dir: Option<&'a Path>,
    /// Non-finite depths and confidences are invalid pixels instead of errors.
    pub nonfinite_as_invalid: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Also return one normal per point (the scene's depth in 3-D, [`SceneNormals`]).
    pub normals: bool,
    /// Merge chains of pixels into points instead ([`super::fuse_merge`]).
    pub merge: MergeArgs,
}

/// [`fuse_scene`], also returning one normal per point when `opts.normals` ([`SceneNormals`],
/// built from every reference view before fusing).
pub fn fuse_scene_normals(fuser: &Fuser, scene: &Scene, depths: &Path, opts: FuseOptions<'_>) -> Result<FusedScene> {
    let FuseOptions {
        mask_dir,
        nonfinite_as_invalid,
        progress,
        normals,
        merge: _,
    } = opts;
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
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} views  {msg}").unwrap());
    let t0 = Instant::now();
    let mut cloud = PointCloud::default();
    let mut all_normals: Option<Vec<[f32; 3]>> = normals.then(Vec::new);
    let plan: Vec<(u32, Vec<u32>)> = todo.iter().map(|p| (*p).clone()).collect();
    let scene_normals = if normals {
        Some(SceneNormals::build(&mut dir, &plan, fuser.params.photo)?)
    } else {
        None
    };
    for (r, srcs) in todo {
        bar.set_message(format!("view {r}"));
        let reference = SceneNormals::reference_of(scene_normals.as_ref(), &mut dir, *r)?;
        let sources = srcs.iter().map(|s| dir.source(*s)).collect::<Result<Vec<_>>>()?;
        let refs: Vec<&DepthView> = sources.iter().map(|v| &**v).collect();
        let mut vc = fuser.fuse_view(&reference, &refs)?;
        summary.nonfinite_values += vc.nonfinite_depth + vc.nonfinite_confidence;
        if let (Some(all), Some(sn)) = (all_normals.as_mut(), &scene_normals) {
            let n = sn.world(*r).unwrap_or_default();
            all.extend(n.iter().zip(&vc.mask).filter(|(_, m)| **m != 0).map(|(n, _)| *n));
        }
        let name = scene.view(*r).map(|v| v.name.clone()).unwrap_or_else(|| format!("{r:08}"));
        if let Some(m) = mask_dir {
            write_gray_png_atomic(&m.join(format!("{name}_final.png")), vc.width, vc.height, &vc.mask)?;
        }
        summary.per_view.push((name, vc.stats));
        cloud.append(&mut vc);
        summary.views += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    summary.points = cloud.len();
    summary.seconds = t0.elapsed().as_secs_f64();
    if let Some(n) = &all_normals
        && n.len() != cloud.len()
    {
        return Err(Error::Invalid(format!(
            "fusion kept {} points but {} mask pixels",
            cloud.len(),
            n.len()
        )));
    }
    Ok(FusedScene {
        cloud,
        normals: all_normals,
        summary,
    })
}

/// The mask folder used when none is given: `mask/` next to the PLY.
pub fn default_mask_dir(ply: &Path) -> PathBuf {
    ply.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .join("mask")
}

/// Fuses and writes the PLY `out` (with normals when `opts.normals`); returns the summary
/// and the cloud. Masks go to `opts.mask_dir`, or to [`default_mask_dir`] when it is `None`.
pub fn fuse_to_file(
    gpu: std::sync::Arc<Gpu>,
    scene: &Scene,
    depths: &Path,
    out: &Path,
    params: FusionParams,
    opts: FuseOptions<'_>,
) -> Result<(FuseSummary, PointCloud)> {
    let fuser = Fuser::new(gpu, params)?;
    let masks = opts.mask_dir.map(Path::to_path_buf).unwrap_or_else(|| default_mask_dir(out));
    let opts = FuseOptions {
        mask_dir: Some(&masks),
        ..opts
    };
    let FusedScene {
        cloud,
        normals: point_normals,
        mut summary,
    } = if opts.merge.merge {
        super::fuse_merge::fuse_scene_merged(scene, depths, &params, opts)?
    } else {
        fuse_scene_normals(&fuser, scene, depths, opts)?
    };
    let t = Instant::now();
    write_ply_normals(out, &cloud, point_normals.as_deref())?;
    summary.seconds += t.elapsed().as_secs_f64();
    Ok((summary, cloud))
}

pub fn run(a: &FuseArgs) -> Result<()> {
    let scene = super::infer::open_scene(&a.scene)?;
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let (s, cloud) = fuse_to_file(
        gpu,
        &scene,
        &a.depths,
        &a.out,
        a.thresholds.into(),
        FuseOptions {
            mask_dir: a.mask_dir.as_deref(),
            nonfinite_as_invalid: a.nonfinite_as_invalid,
            progress: true,
            normals: a.normals,
            merge: a.merge,
        },
    )?;
    eprint!("{}", s.filter_report(&a.thresholds.into()));
    eprintln!("{s}; wrote {}", a.out.display());
    if let Some(p) = &a.preview {
        write_preview(&scene, &a.depths, &cloud, a.preview_yaw, p)?;
        eprintln!("preview of {} points written to {}", cloud.len(), p.display());
    }
    Ok(())
}

/// Draws `cloud` from the first reference view's camera turned by `yaw` degrees about the
/// cloud's median point ([`crate::fusion::preview`]) and writes it as a PNG.
pub fn write_preview(scene: &Scene, depths: &Path, cloud: &PointCloud, yaw: f32, path: &Path) -> Result<()> {
    use crate::fusion::preview::{median_point, orbit, render_cloud};
    let Some((id, _)) = scene.pairs.iter().find(|(_, s)| !s.is_empty()) else {
        return Err(Error::Invalid("preview: the scene has no reference view with sources".into()));
    };
    if !yaw.is_finite() {
        return Err(Error::Invalid(format!(
            "--preview-yaw must be a finite number of degrees, got {yaw}"
        )));
    }
    let view = DepthDir::new(scene, depths).reference(*id)?;
    let cam = orbit(&view.camera, median_point(cloud), yaw);
    let rgb = render_cloud(cloud, &cam, view.width, view.height);
    crate::io::image::write_png_atomic(path, view.width, view.height, &rgb)
}
