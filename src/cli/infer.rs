//! `ddlmvs infer`: depth, confidence and previews for the views of a scene.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::engine::{Engine, EngineConfig, ImageInput, PreparedImage, ViewResult, round_to_8};
use crate::error::{Error, Result};
use crate::gpu::CompileStats;
use crate::io::camera::Camera;
use crate::io::checkpoint::StateDict;
use crate::io::exr_io::write_exr_channels;
use crate::io::image::{finite_range, write_preview_png};
use crate::io::pfm::write_pfm;
use crate::io::safetensors_io::save_safetensors;
use crate::io::scene::Scene;
use crate::model::{HeadKind, Weights};

#[derive(clap::Args, Debug)]
pub struct InferArgs {
    /// Scene folder: the MVSNet layout (images/, cams/, pair.txt), a COLMAP workspace
    /// (images/ and sparse/ or sparse/0/ with cameras, images, points3D as .bin or .txt), or a
    /// transforms.json folder (instant-ngp / nerfstudio). Depth ranges and source views that
    /// the files lack (cam.txt without a range, no pair.txt) are derived from the cameras.
    pub scene: PathBuf,
    /// Weights: a PatchmatchNet or DDL-MVS `.ckpt` or its safetensors conversion (default:
    /// the bundled PatchmatchNet weights, params_000007; with `--head ddl`, our bundled
    /// trained DDL-MVS weights; both compiled into the binary).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Reference views, e.g. `0,3-5` (default: every view with sources in pair.txt; for a
    /// COLMAP workspace the ids are COLMAP image ids).
    #[arg(long)]
    pub views: Option<String>,
    /// Source views per reference view (best first from pair.txt).
    #[arg(long, default_value_t = 4)]
    pub src_views: usize,
    /// Downscale images whose larger side exceeds this (OpenCV-style linear resize).
    #[arg(long)]
    pub max_dim: Option<u32>,
    /// Seeded random jitter for the stratified initialisation (default: fixed 0.5, reproducible).
    #[arg(long)]
    pub seed: Option<u32>,
    /// Device memory a view may hold, e.g. `2G` or `1536M` (binary units; a plain number is
    /// MiB). Default: 16 times the device's largest storage buffer, 2 GiB at WebGPU's
    /// default limits. The full-resolution refinement runs in tiles where the whole image
    /// would exceed it or a storage binding.
    #[arg(long, value_parser = parse_mebibytes)]
    pub max_gpu_memory: Option<u64>,
    /// Refinement head (default: from the tensor names; DDL-MVS checkpoints
    /// have `upsample_net.mlpconv*`; without --weights, PatchmatchNet's). With `ddl`
    /// (bundled trained weights unless --weights is given), also writes edge/, mixture/
    /// (EXR: mu0, mu1, sigma0, sigma1, pi0, edge, mode) and edge / pi0 previews.
    #[arg(long, value_parser = ["patchmatchnet", "ddl"])]
    pub head: Option<String>,
    /// Propagation at stage 3 iteration 1 (auto: on for PatchmatchNet's head, off for DDL-MVS's).
    #[arg(long, default_value = "auto", value_parser = ["auto", "on", "off"])]
    pub stage3_propagation: String,
    /// Also write every intermediate tensor to DIR/tensors/{id}.safetensors.
    #[arg(long)]
    pub dump: bool,
    /// Output layout: `mvsnet` (depth_est/, confidence/, previews) or `colmap`: the same, and
    /// DIR also becomes a COLMAP dense workspace (images/, sparse/, stereo/depth_maps/,
    /// stereo/normal_maps/, stereo/fusion.cfg, stereo/patch-match.cfg) that `colmap
    /// stereo_fusion` reads.
    #[arg(long, default_value = "mvsnet", value_parser = ["mvsnet", "colmap"])]
    pub format: String,
    /// With `--format colmap`: pixels with confidence at or below this are invalid (0) in the
    /// `.geometric.bin` depth and normal maps (the `.photometric.bin` ones keep every pixel).
    #[arg(long, default_value_t = 0.5)]
    pub colmap_confidence: f32,
}

/// `2G`, `1536M`, `512K` (binary units) or a plain number of MiB, in bytes.
pub fn parse_mebibytes(s: &str) -> std::result::Result<u64, String> {
    let t = s.trim().trim_end_matches("iB").trim_end_matches('B');
    let (num, shift) = match t.char_indices().last() {
        Some((i, 'G' | 'g')) => (&t[..i], 30),
        Some((i, 'M' | 'm')) => (&t[..i], 20),
        Some((i, 'K' | 'k')) => (&t[..i], 10),
        _ => (t, 20),
    };
    let v: f64 = num.trim().parse().map_err(|_| format!("`{s}` is not a size like 2G or 1536M"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("`{s}`: the size must be positive"));
    }
    Ok((v * (1u64 << shift) as f64) as u64)
}

/// Parses `0,3-5` into [0, 3, 4, 5].
pub fn parse_view_list(s: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || Error::Invalid(format!("--views: `{part}` is not a view id or range like 3-5"));
        if let Some((a, b)) = part.split_once('-') {
            let (a, b): (u32, u32) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
            if a > b {
                return Err(bad());
            }
            out.extend(a..=b);
        } else {
            out.push(part.parse().map_err(|_| bad())?);
        }
    }
    if out.is_empty() {
        return Err(Error::Invalid("--views: no view given".into()));
    }
    Ok(out)
}

/// The reference views to run and their sources.
pub fn plan_views(scene: &Scene, views: Option<&str>, src_views: usize) -> Result<Vec<(u32, Vec<u32>)>> {
    if src_views == 0 {
        return Err(Error::Invalid("--src-views must be at least 1".into()));
    }
    let wanted: Option<Vec<u32>> = views.map(parse_view_list).transpose()?;
    let mut plan = Vec::new();
    for (r, srcs) in &scene.pairs {
        if let Some(w) = &wanted
            && !w.contains(r)
        {
            continue;
        }
        if srcs.is_empty() {
            if wanted.is_some() {
                return Err(Error::Invalid(format!(
                    "view {r} has no source views in {}",
                    scene.pairs_file().display()
                )));
            }
            continue;
        }
        plan.push((*r, srcs.iter().take(src_views).copied().collect()));
    }
    if let Some(w) = &wanted {
        for id in w {
            if !plan.iter().any(|(r, _)| r == id) {
                return Err(Error::Invalid(format!(
                    "view {id} is not a reference view in {}",
                    scene.pairs_file().display()
                )));
            }
        }
    }
    if plan.is_empty() {
        return Err(Error::Invalid("no reference view to process".into()));
    }
    Ok(plan)
}

/// Opens a scene (either layout) and prints its notes (e.g. images COLMAP did not register).
pub fn open_scene(root: &Path) -> Result<Scene> {
    let scene = Scene::open(root)?;
    for n in &scene.notes {
        eprintln!("note: {n}");
    }
    Ok(scene)
}

pub fn run(a: &InferArgs) -> Result<()> {
    if !a.colmap_confidence.is_finite() {
        return Err(Error::Invalid(format!(
            "--colmap-confidence must be a finite number, got {}",
            a.colmap_confidence
        )));
    }
    let scene = open_scene(&a.scene)?;
    let plan = plan_views(&scene, a.views.as_deref(), a.src_views)?;
    let mut config = EngineConfig::default().with_seed(a.seed);
    config.network.tiling.max_gpu_bytes = a.max_gpu_memory;
    config.head = a.head.as_deref().map(str::parse).transpose()?;
    let weights = Weights::load_for_head(a.weights.as_deref(), config.head)?;
    config.stage3_propagation = match a.stage3_propagation.as_str() {
        "on" => Some(true),
        "off" => Some(false),
        _ => None,
    };
    let engine = Engine::new(&weights, config)?;
    eprintln!(
        "device: {}; weights: {}; head: {}; stage-3 first-iteration propagation: {}",
        engine.gpu.adapter_name,
        Weights::source_name_for_head(a.weights.as_deref(), config.head),
        engine.head().name(),
        if engine.config.network.propagate_stage3_first {
            "on"
        } else {
            "off"
        }
    );
    let summary = run_plan(&engine, &scene, &plan, a.max_dim, &a.out, a.dump)?;
    eprintln!("{summary}");
    if a.format == "colmap" {
        let normals = voxel_normals(&scene, &a.out, &plan, a.colmap_confidence)?;
        let dense = crate::io::colmap::dense::write_dense_workspace(&scene, &plan, &a.out, &a.out, a.colmap_confidence, &normals)?;
        eprintln!("{dense}");
    }
    Ok(())
}

/// For `--format colmap`: the normals written for each view, from the voxel grid of every
/// view's multi-view consensus depth ([`crate::fusion::voxel_normals::SceneNormals`]); pixels
/// with `confidence <= min_confidence` add no points. Prints the grid's size.
pub fn voxel_normals<'a>(
    scene: &'a Scene,
    depths: &'a Path,
    plan: &'a [(u32, Vec<u32>)],
    min_confidence: f32,
) -> Result<crate::io::colmap::dense::ViewNormalsFn<'a>> {
    use crate::fusion::{load::DepthDir, voxel_normals::SceneNormals};
    let t = Instant::now();
    let normals = SceneNormals::build(&mut DepthDir::new(scene, depths), plan, min_confidence)?;
    let (size, voxels) = normals.grid_size();
    eprintln!(
        "normals: {voxels} voxels of {size:.4} scene units with a plane, from {} views' consensus depth in {:.1} s",
        plan.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(Box::new(move |id| Ok(normals.normals(id).map(|(n, _)| n))))
}

/// A [`Error::DeviceLimit`] or [`Error::MemoryBudget`] of view `id` (network input `size` =
/// `(h, w)`) as a message that names the image, its size, the limit, what is still not
/// tiled and the option that helps; other errors unchanged.
fn over_limit_context(e: Error, scene: &Scene, id: u32, size: (usize, usize)) -> Error {
    let (needed, limit, what) = match e {
        Error::DeviceLimit { needed, limit } => (
            needed,
            limit,
            format!(
                "one of its tensors needs {} MiB, over this device's {} MiB per storage binding (WebGPU's default 128 MiB), \
                 even with the view in windows (set DDLMVS_VIEW_TILE to smaller windows)",
                needed >> 20,
                limit >> 20
            ),
        ),
        Error::MemoryBudget { needed, budget } => (
            needed,
            budget,
            format!(
                "it needs {} MiB of device memory even in its smallest windows, over the budget of {} MiB; \
                 raise it with --max-gpu-memory",
                needed >> 20,
                budget >> 20
            ),
        ),
        e => return e,
    };
    let path = scene.view(id).map(|v| v.image_path.display().to_string()).unwrap_or_default();
    let side = size.0.max(size.1) as f64;
    // buffers grow with the pixel count; 10 % of room for the rounding to multiples of 8
    let fit = ((side * (limit as f64 / needed as f64).sqrt() * 0.9) as usize / 8 * 8).max(8);
    Error::Invalid(format!(
        "view {id} ({path}): at {}x{} ({:.1} MP) {what}; or run it smaller with --max-dim {fit}",
        size.1,
        size.0,
        (size.0 * size.1) as f64 / 1e6,
    ))
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct RunSummary {
    pub views: usize,
    /// Images whose features were computed (each at most once while needed).
    pub feature_extractions: usize,
    /// Wall seconds of the whole run, compilation included.
    pub seconds: f64,
    /// Pipelines compiled ahead of the views (their time is part of `seconds`).
    pub compile: CompileStats,
    /// Highest device memory held while a view ran (features cached for later views included).
    pub peak_gpu_bytes: u64,
    pub out: PathBuf,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let run = self.seconds - self.compile.seconds;
        if self.compile.pipelines > 0 {
            write!(f, "{}; ", self.compile)?;
        }
        write!(
            f,
            "{} views in {:.1} s ({:.2} s per view), {} feature extractions, peak GPU memory {:.1} MiB; outputs in {}",
            self.views,
            run,
            run / self.views.max(1) as f64,
            self.feature_extractions,
            self.peak_gpu_bytes as f64 / 1048576.0,
            self.out.display()
        )
    }
}

/// Runs every planned view, reusing each image's features while later views need them.
pub fn run_plan(
    engine: &Engine,
    scene: &Scene,
    plan: &[(u32, Vec<u32>)],
    max_dim: Option<u32>,
    out: &Path,
    dump: bool,
) -> Result<RunSummary> {
    create_output_dirs(out, engine.head() == HeadKind::Ddl, dump)?;
    let last_use = last_uses(plan);
    let bar = ProgressBar::new(plan.len() as u64);
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} views  {msg}").unwrap());
    let mut features = FeatureCache {
        engine,
        scene,
        max_dim,
        images: HashMap::new(),
        extracted: 0,
        compile: CompileStats::default(),
    };
    let t0 = Instant::now();
    let mut peak = 0u64;
    for (i, (r, srcs)) in plan.iter().enumerate() {
        bar.set_message(format!("view {r}"));
        let size = scene.network_image_size(*r, max_dim)?;
        let tile = engine
            .view_tile((round_to_8(size.0), round_to_8(size.1)))
            .map_err(|e| over_limit_context(e, scene, *r, size))?;
        let (res, camera) = match tile {
            Some(tile) => {
                // each image's features are computed once for the view, in windows
                features.extracted += 1 + srcs.len();
                infer_in_windows(engine, scene, (*r, srcs), max_dim, tile, dump, &bar)?
            }
            None => {
                for id in std::iter::once(r).chain(srcs) {
                    features.prepare(*id, *r, srcs.len(), &bar)?;
                }
                let reference = &features.images[r];
                let sources: Vec<&PreparedImage> = srcs.iter().map(|s| &features.images[s]).collect();
                let res = engine
                    .infer_view(reference, &sources, dump)
                    .map_err(|e| over_limit_context(e, scene, *r, size))?;
                (res, reference.view.camera)
            }
        };
        peak = peak.max(res.peak_gpu_bytes);
        let name = scene.view(*r).map(|v| v.name.clone()).unwrap_or_else(|| format!("{r:08}"));
        write_view_outputs(out, &name, &camera, res, dump)?;
        features.images.retain(|id, _| last_use[id] > i);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(RunSummary {
        views: plan.len(),
        feature_extractions: features.extracted,
        seconds: t0.elapsed().as_secs_f64(),
        compile: features.compile,
        peak_gpu_bytes: peak,
        out: out.to_path_buf(),
    })
}

/// View `r` with sources `srcs` in windows of at most `tile` pixels a side
/// ([`Engine::plan_tiled`], [`Engine::infer_planned`]), its images loaded on the host: the
/// result and the camera.
fn infer_in_windows(
    engine: &Engine,
    scene: &Scene,
    (r, srcs): (u32, &[u32]),
    max_dim: Option<u32>,
    tile: usize,
    dump: bool,
    bar: &ProgressBar,
) -> Result<(ViewResult, Camera)> {
    if dump {
        return Err(Error::Invalid(format!(
            "view {r} runs in windows (its tensors pass the device's limits), and --dump writes whole-view tensors; \
             leave --dump out or shrink it with --max-dim"
        )));
    }
    let ids: Vec<u32> = std::iter::once(r).chain(srcs.iter().copied()).collect();
    let mut images = scene.load_network_views(&ids, max_dim)?.into_iter();
    let (image, camera) = images.next().ok_or_else(|| Error::Invalid(format!("view {r} has no image")))?;
    let reference = ImageInput { image, camera };
    let sources: Vec<ImageInput> = images.map(|(image, camera)| ImageInput { image, camera }).collect();
    let (h, w) = (reference.image.shape[1], reference.image.shape[2]);
    let plan = engine
        .plan_tiled(&reference, &sources, tile)
        .map_err(|e| over_limit_context(e, scene, r, (h, w)))?;
    bar.suspend(|| {
        eprintln!(
            "view {r}: {w}x{h} ({:.1} MP) is over what one pass may hold on this device; it runs in {} windows of {}x{} \
             ({} px of context around each tile), each against source crops of {}x{}",
            (w * h) as f64 / 1e6,
            plan.tiles.len(),
            plan.window.1,
            plan.window.0,
            crate::model::view_tiles::VIEW_HALO,
            plan.source.1,
            plan.source.0
        )
    });
    let progress = |done: usize, n: usize| bar.set_message(format!("view {r} ({w}x{h}): window {}/{n}", (done + 1).min(n)));
    let res = engine
        .infer_planned(&reference, &sources, &plan, &progress)
        .map_err(|e| over_limit_context(e, scene, r, (h, w)))?;
    Ok((res, camera))
}

/// The output folders of a run: the DDL head adds `edge/` and `mixture/`, `dump` adds `tensors/`.
fn create_output_dirs(out: &Path, ddl: bool, dump: bool) -> Result<()> {
    let subs: &[&str] = if ddl {
        &["depth_est", "confidence", "preview", "edge", "mixture"]
    } else {
        &["depth_est", "confidence", "preview"]
    };
    for sub in subs {
        std::fs::create_dir_all(out.join(sub)).map_err(|e| Error::io(out.join(sub), e))?;
    }
    if dump {
        std::fs::create_dir_all(out.join("tensors")).map_err(|e| Error::io(out.join("tensors"), e))?;
    }
    Ok(())
}

/// The last plan index at which each image is used, to free its features after.
fn last_uses(plan: &[(u32, Vec<u32>)]) -> HashMap<u32, usize> {
    let mut last_use: HashMap<u32, usize> = HashMap::new();
    for (i, (r, srcs)) in plan.iter().enumerate() {
        for id in std::iter::once(r).chain(srcs) {
            last_use.insert(*id, i);
        }
    }
    last_use
}

/// The prepared images (features) of the views still needed, and what preparing them cost.
struct FeatureCache<'a> {
    engine: &'a Engine,
    scene: &'a Scene,
    max_dim: Option<u32>,
    images: HashMap<u32, PreparedImage>,
    /// Images whose features were computed.
    extracted: usize,
    /// Pipelines compiled on the way.
    compile: CompileStats,
}

impl FeatureCache<'_> {
    /// Loads and prepares image `id` unless it is cached; `reference` (with `n_sources`
    /// sources) is the view it is needed for, named in device-limit errors.
    fn prepare(&mut self, id: u32, reference: u32, n_sources: usize, bar: &ProgressBar) -> Result<()> {
        if self.images.contains_key(&id) {
            return Ok(());
        }
        let (image, camera) = self.scene.load_network_image(id, self.max_dim)?;
        let size = (image.shape[1], image.shape[2]);
        let at = |e| over_limit_context(e, self.scene, reference, size);
        // The first image of a size compiles every kernel of its views at once.
        let c = self.engine.precompile(size, n_sources).map_err(at)?;
        if c.pipelines > 0 {
            bar.suspend(|| eprintln!("{c}"));
            self.compile.pipelines += c.pipelines;
            self.compile.seconds += c.seconds;
            self.compile.threads = c.threads;
        }
        let prepared = self.engine.prepare(&ImageInput { image, camera }).map_err(at)?;
        self.images.insert(id, prepared);
        self.extracted += 1;
        Ok(())
    }
}

/// Writes view `name`'s depth, confidence, previews, the DDL head's maps and (with `dump`)
/// every tensor; `camera`'s depth range scales the depth preview when the map has none.
fn write_view_outputs(out: &Path, name: &str, camera: &Camera, res: ViewResult, dump: bool) -> Result<()> {
    let (h, w) = (res.depth.shape[0], res.depth.shape[1]);
    write_pfm(&out.join("depth_est").join(format!("{name}.pfm")), w, h, &res.depth.data)?;
    write_pfm(&out.join("confidence").join(format!("{name}.pfm")), w, h, &res.confidence.data)?;
    let (lo, hi) = finite_range(&res.depth.data).unwrap_or((camera.depth_min, camera.depth_max));
    let preview = |suffix: &str| out.join("preview").join(format!("{name}_{suffix}.png"));
    write_preview_png(&preview("depth"), &res.depth.data, w, h, lo, hi)?;
    write_preview_png(&preview("confidence"), &res.confidence.data, w, h, 0.0, 1.0)?;
    if let Some(m) = &res.mixture {
        write_pfm(&out.join("edge").join(format!("{name}.pfm")), w, h, &m.edge.data)?;
        let channels: Vec<(&str, &[f32])> = m
            .named()
            .iter()
            .map(|(k, t)| (if *k == "mode_mask" { "mode" } else { *k }, t.data.as_slice()))
            .collect();
        write_exr_channels(&out.join("mixture").join(format!("{name}.exr")), w, h, &channels)?;
        write_preview_png(&preview("edge"), &m.edge.data, w, h, 0.0, 1.0)?;
        write_preview_png(&preview("pi0"), &m.pi0.data, w, h, 0.0, 1.0)?;
    }
    if dump {
        let mut sd = StateDict::new();
        for (k, t) in res.tensors {
            sd.insert(k, t);
        }
        if let Some(m) = res.mixture {
            for (k, t) in m.named() {
                sd.insert(k, t.clone());
            }
        }
        sd.insert("depth", res.depth);
        sd.insert("confidence", res.confidence);
        save_safetensors(&out.join("tensors").join(format!("{name}.safetensors")), &sd, None)?;
    }
    Ok(())
}
