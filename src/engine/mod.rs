//! The library entry point: an `Engine` holds the device, the loaded network
//! and its configuration, and turns images + cameras (from memory) into depth
//! and confidence maps.

use std::cell::RefCell;
use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::gpu::{CommandList, CompileStats, Gpu, GpuTensor, KernelSpec};
use crate::io::camera::Camera;
use crate::model::ddl_head::MIXTURE_CHANNELS;
use crate::model::network::{Flush, PreparedView, ViewTensors};
use crate::model::patchmatch::Jitter;
use crate::model::{HeadKind, NetworkConfig, PatchmatchNet, Weights};
use crate::nn::resize::{Filter, Planes, Resampling, record_resize_planes};
use crate::tensor::HostTensor;

mod tiled;
pub use tiled::{VIEW_BYTES_PER_PX, VIEW_TILE_ENV};

/// Engine options.
#[derive(Clone, Copy, Debug, Default)]
pub struct EngineConfig {
    pub network: NetworkConfig,
    /// Refinement head; `None` picks it from the tensor names (DDL-MVS when
    /// `upsample_net.mlpconv0.conv.weight` is present).
    pub head: Option<HeadKind>,
    /// Propagation at stage 3 iteration 1; `None` follows the head's model
    /// (PatchmatchNet: on, DDL-MVS: off). Written into
    /// `network.propagate_stage3_first` when the engine is made.
    pub stage3_propagation: Option<bool>,
}

impl EngineConfig {
    /// Seeded random jitter for the stratified initialisation (default: fixed 0.5).
    pub fn with_seed(mut self, seed: Option<u32>) -> Self {
        self.network.jitter = match seed {
            Some(s) => Jitter::Seeded(s),
            None => Jitter::Fixed(0.5),
        };
        self
    }
}

/// An image in memory: `[3, H, W]` RGB in [0, 1], with its camera.
#[derive(Clone, Debug)]
pub struct ImageInput {
    pub image: HostTensor,
    pub camera: Camera,
}

/// One image uploaded, resized to a multiple of 8 and with its features
/// computed; reuse it for every reference view that needs it.
pub struct PreparedImage {
    pub view: PreparedView,
    /// Size before rounding to a multiple of 8.
    pub original_size: (usize, usize),
}

impl PreparedImage {
    /// Device bytes held by this image (pixels + features).
    pub fn bytes(&self) -> u64 {
        self.view.image.bytes() + self.view.features.bytes()
    }
    pub fn network_size(&self) -> (usize, usize) {
        (self.view.image.shape[1], self.view.image.shape[2])
    }
}

/// The DDL-MVS head's mixture per pixel, each `[H, W]` at the input size
/// (SPEC 4.2). Depth-like maps are metric (the cameras' units).
#[derive(Clone, Debug)]
pub struct MixtureMaps {
    /// Mode centres `(up2(Dn) + mu_k) R + dmin`.
    pub mu0: HostTensor,
    pub mu1: HostTensor,
    /// Laplacian scales, `clamp(sigmoid(.), 0.01, 1) R`.
    pub sigma0: HostTensor,
    pub sigma1: HostTensor,
    /// Weight of mode 0 (alpha); mode 1 has `1 - pi0`.
    pub pi0: HostTensor,
    /// Depth-discontinuity probability.
    pub edge: HostTensor,
    /// 1 where mode 0 was chosen (`pi0 / sigma0 > pi1 / sigma1`), else 0.
    pub mode_mask: HostTensor,
}

impl MixtureMaps {
    /// The maps under the reference's names: mu0, mu1, sigma0, sigma1, pi0, edge, mode_mask.
    pub fn named(&self) -> [(&'static str, &HostTensor); 7] {
        [
            ("mu0", &self.mu0),
            ("mu1", &self.mu1),
            ("sigma0", &self.sigma0),
            ("sigma1", &self.sigma1),
            ("pi0", &self.pi0),
            ("edge", &self.edge),
            ("mode_mask", &self.mode_mask),
        ]
    }
}

/// Results of one reference view, on the host.
#[derive(Clone, Debug)]
pub struct ViewResult {
    /// Refined depth `[H, W]` at the input size.
    pub depth: HostTensor,
    /// Photometric confidence `[H, W]`.
    pub confidence: HostTensor,
    /// The DDL head's mixture and edge maps (`None` with PatchmatchNet's head).
    pub mixture: Option<MixtureMaps>,
    /// Every intermediate under the reference names, when requested.
    pub tensors: Vec<(String, HostTensor)>,
    /// Peak device bytes allocated while this view ran (cached features included).
    pub peak_gpu_bytes: u64,
}

pub struct Engine {
    pub gpu: Arc<Gpu>,
    pub net: PatchmatchNet,
    pub config: EngineConfig,
    /// (image size, source views) whose pipelines `precompile` compiled.
    compiled_for: Mutex<HashSet<((usize, usize), usize)>>,
}

/// What `record_infer` leaves: the network's tensors, depth and confidence at
/// the input size, and the mixture with its mode mask.
type Recorded = (ViewTensors, GpuTensor, GpuTensor, Option<(GpuTensor, GpuTensor)>);

/// A camera looking down +z with a centred principal point: enough to
/// record a view's kernels (its values only reach uniform buffers).
fn synthetic_camera(h: usize, w: usize) -> Camera {
    let f = w.max(h) as f32;
    let mut extrinsic = [[0f32; 4]; 4];
    for (i, row) in extrinsic.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    Camera {
        extrinsic,
        intrinsic: [[f, 0.0, w as f32 / 2.0], [0.0, f, h as f32 / 2.0], [0.0, 0.0, 1.0]],
        depth_min: 1.0,
        depth_max: 2.0,
    }
}

/// Environment variable: tiles of at most this many pixels a side for the full-resolution
/// refinement, whatever fits (tests and measurements; src/model/tiling.rs).
pub const TILE_ENV: &str = "DDLMVS_TILE";

/// The value of the tile-side variable `var`, when set: a whole number of pixels of at least 8.
fn forced_tile(var: &str) -> Result<Option<usize>> {
    let Ok(v) = std::env::var(var) else { return Ok(None) };
    match v.trim().parse::<usize>() {
        Ok(t) if t >= 8 => Ok(Some(t)),
        _ => Err(Error::Invalid(format!("{var}={v}: expected a tile side in pixels, at least 8"))),
    }
}

/// `(H, W)` of a `[3, H, W]` image tensor the engine takes: at least 16x16, every value finite.
fn checked_image_size(t: &HostTensor) -> Result<(usize, usize)> {
    if t.shape.len() != 3 || t.shape[0] != 3 {
        return Err(Error::Invalid(format!("image tensor must be [3, H, W], got {:?}", t.shape)));
    }
    let (h, w) = (t.shape[1], t.shape[2]);
    if h < 16 || w < 16 {
        return Err(Error::Invalid(format!("image of {w}x{h} is too small (at least 16x16)")));
    }
    if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!("image pixel value {i} is not finite")));
    }
    Ok((h, w))
}

/// `camera` of an `(h, w)` image resized to the network size `(nh, nw)` (K's rows scaled in f32).
fn network_camera(camera: &Camera, (h, w): (usize, usize), (nh, nw): (usize, usize)) -> Camera {
    camera.scaled(nw as f32 / w as f32, nh as f32 / h as f32)
}

/// Python's round-half-to-even of `n / 8`, times 8 (PatchmatchNet's size rule).
pub fn round_to_8(n: usize) -> usize {
    let q = n / 8;
    let r = n % 8;
    let q = if r > 4 || (r == 4 && q % 2 == 1) { q + 1 } else { q };
    (q * 8).max(8)
}

impl Engine {
    /// Opens the default GPU adapter and loads the weights.
    pub fn new(weights: &Weights, config: EngineConfig) -> Result<Engine> {
        Self::with_gpu(Gpu::new()?, weights, config)
    }

    /// Uses a device the host application already owns (e.g. a renderer's).
    pub fn with_device(device: wgpu::Device, queue: wgpu::Queue, weights: &Weights, config: EngineConfig) -> Result<Engine> {
        Self::with_gpu(Gpu::from_device(device, queue, "host device".into()), weights, config)
    }

    pub fn with_gpu(gpu: Arc<Gpu>, weights: &Weights, mut config: EngineConfig) -> Result<Engine> {
        let net = PatchmatchNet::load_with_head(weights, &gpu, config.head)?;
        if config.network.tiling.tile.is_none() {
            config.network.tiling.tile = forced_tile(TILE_ENV)?;
        }
        if config.network.tiling.view_tile.is_none() {
            config.network.tiling.view_tile = forced_tile(VIEW_TILE_ENV)?;
        }
        config.network.propagate_stage3_first = config.stage3_propagation.unwrap_or(net.head_kind().propagate_stage3_first());
        Ok(Engine {
            gpu,
            net,
            config,
            compiled_for: Mutex::default(),
        })
    }

    /// The refinement head in use.
    pub fn head(&self) -> HeadKind {
        self.net.head_kind()
    }

    /// Uploads an image, rounds its size to a multiple of 8 (bilinear, with
    /// the intrinsics scaled, SPEC 1.3) and extracts its features.
    pub fn prepare(&self, input: &ImageInput) -> Result<PreparedImage> {
        let t = &input.image;
        let (h, w) = checked_image_size(t)?;
        let mut list = CommandList::new();
        let raw = self.gpu.upload(&[3, h, w], &t.data);
        let submit = |l: &CommandList| self.gpu.submit(l);
        let view = self.record_image(&mut list, raw, input.camera, Some(&submit))?;
        self.gpu.submit(&list)?;
        Ok(PreparedImage {
            view,
            original_size: (h, w),
        })
    }

    /// Records the resize to a multiple of 8 (with the intrinsics scaled) and
    /// the features of an uploaded `[3, H, W]` image.
    fn record_image(&self, list: &mut CommandList, raw: GpuTensor, mut camera: Camera, flush: Option<Flush>) -> Result<PreparedView> {
        let (h, w) = (raw.shape[1], raw.shape[2]);
        let (nh, nw) = (round_to_8(h), round_to_8(w));
        let g = &self.gpu;
        let image = if (nh, nw) == (h, w) {
            raw
        } else {
            let out = resized(g, list, Planes::of(&raw, 3, (h, w)), &[3, nh, nw], Filter::Bilinear);
            camera = network_camera(&camera, (h, w), (nh, nw));
            out
        };
        let features = self.net.record_features(g, list, &image, &self.config.network.tiling, flush)?;
        Ok(PreparedView { image, features, camera })
    }

    /// Every kernel a view of `size` (height, width, before rounding) with
    /// `sources` source views needs, features included, recorded on scratch
    /// tensors and a synthetic camera: nothing is submitted.
    pub fn kernels_for(&self, size: (usize, usize), sources: usize) -> Result<Vec<KernelSpec>> {
        let (h, w) = size;
        let specs = RefCell::new(Vec::new());
        let keep = |l: &CommandList| {
            specs.borrow_mut().extend(l.dispatches.iter().map(|d| d.kernel.clone()));
        };
        let mut list = CommandList::new();
        let flush = |l: &CommandList| {
            keep(l);
            Ok(())
        };
        let view = self.record_image(&mut list, self.gpu.tensor(&[3, h, w]), synthetic_camera(h, w), Some(&flush))?;
        keep(&list);
        let image = PreparedImage { view, original_size: size };
        let srcs = vec![&image; sources.max(1)];
        let mut list = CommandList::new();
        self.record_infer(&mut list, &image, &srcs, &self.config.network, Some(&flush))?;
        keep(&list);
        Ok(specs.into_inner())
    }

    /// Compiles, all at once and in parallel, every pipeline a view of `size`
    /// (height, width) with `sources` source views needs, unless done before;
    /// returns what this call compiled. `infer_view` calls it by itself; call
    /// it first to keep compilation out of the first view's time.
    pub fn precompile(&self, size: (usize, usize), sources: usize) -> Result<CompileStats> {
        let key = (size, sources.max(1));
        if self.compiled_for.lock().unwrap().contains(&key) {
            return Ok(CompileStats::default());
        }
        let specs = self.kernels_for(size, sources)?;
        let stats = self.gpu.prepare_specs(&specs)?;
        self.compiled_for.lock().unwrap().insert(key);
        Ok(stats)
    }

    /// Runs the network for one reference view. With `dump`, every
    /// intermediate is downloaded under the reference tensor names.
    pub fn infer_view(&self, reference: &PreparedImage, sources: &[&PreparedImage], dump: bool) -> Result<ViewResult> {
        let size = reference.network_size();
        for s in sources {
            if s.network_size() != size || s.original_size != reference.original_size {
                return Err(Error::Invalid(format!(
                    "source image is {}x{}, the reference {}x{}: all images of a view must have one size",
                    s.original_size.1, s.original_size.0, reference.original_size.1, reference.original_size.0
                )));
            }
        }
        self.infer_window(reference, sources, dump)
    }

    /// [`Engine::infer_view`] with sources of any size, e.g. crops of larger images with their
    /// cameras moved to match (a window of a view in windows, src/engine/tiled.rs). Each
    /// source's camera must describe its own image.
    pub fn infer_window(&self, reference: &PreparedImage, sources: &[&PreparedImage], dump: bool) -> Result<ViewResult> {
        self.infer_at(reference, sources, dump, None)
    }

    /// [`Engine::infer_window`] of the window at `window` = `(x, y, view width)` (image
    /// pixels) of a larger view, whose seeded draws are then the whole view's.
    fn infer_at(
        &self,
        reference: &PreparedImage,
        sources: &[&PreparedImage],
        dump: bool,
        window: Option<(usize, usize, usize)>,
    ) -> Result<ViewResult> {
        self.precompile(reference.original_size, sources.len())?;
        let g = &self.gpu;
        g.reset_peak();
        let mut list = CommandList::new();
        let submit = |l: &CommandList| g.submit(l);
        let cfg = NetworkConfig {
            window,
            ..self.config.network
        };
        let (out, depth_t, conf_t, mix_t) = self.record_infer(&mut list, reference, sources, &cfg, Some(&submit))?;
        let (oh, ow) = reference.original_size;
        g.submit(&list)?;
        let depth = HostTensor::new(vec![oh, ow], g.read(&depth_t)?);
        let confidence = HostTensor::new(vec![oh, ow], g.read(&conf_t)?);
        let mixture = match mix_t {
            Some((x, md)) => {
                let all = g.read(&x)?;
                let n = oh * ow;
                let ch = |name: &str| {
                    let k = MIXTURE_CHANNELS.iter().position(|c| *c == name).expect("mixture channel");
                    HostTensor::new(vec![oh, ow], all[k * n..(k + 1) * n].to_vec())
                };
                Some(MixtureMaps {
                    mu0: ch("mu0"),
                    mu1: ch("mu1"),
                    sigma0: ch("sigma0"),
                    sigma1: ch("sigma1"),
                    pi0: ch("pi0"),
                    edge: ch("edge"),
                    mode_mask: HostTensor::new(vec![oh, ow], g.read(&md)?),
                })
            }
            None => None,
        };
        let peak = g.peak_bytes();
        let tensors = if dump {
            self.download_intermediates(reference, &out)?
        } else {
            Vec::new()
        };
        Ok(ViewResult {
            depth,
            confidence,
            mixture,
            tensors,
            peak_gpu_bytes: peak,
        })
    }

    /// Records the network for one view and the resizes back to the input
    /// size: (tensors, depth, confidence, mixture and mode mask).
    fn record_infer(
        &self,
        list: &mut CommandList,
        reference: &PreparedImage,
        sources: &[&PreparedImage],
        cfg: &NetworkConfig,
        flush: Option<Flush>,
    ) -> Result<Recorded> {
        let g = &self.gpu;
        let size = reference.network_size();
        let srcs: Vec<&PreparedView> = sources.iter().map(|s| &s.view).collect();
        let out = self.net.record_view(g, list, &reference.view, &srcs, cfg, flush)?;
        let (oh, ow) = reference.original_size;
        let (depth_t, conf_t) = if (oh, ow) == size {
            (out.depth.clone(), out.confidence.clone())
        } else {
            let d = resized(g, list, Planes::of(&out.depth, 1, size), &[oh, ow], Filter::Bilinear);
            let c = resized(g, list, Planes::of(&out.confidence, 1, size), &[oh, ow], Filter::Nearest);
            (d, c)
        };
        // Mixture: continuous maps bilinear, the mode mask nearest, as depth / confidence.
        let mix_t = out.mixture.as_ref().map(|m| {
            if (oh, ow) == size {
                (m.mixture.clone(), m.mode.clone())
            } else {
                let x = resized(g, list, Planes::of(&m.mixture, 6, size), &[6, oh, ow], Filter::Bilinear);
                let md = resized(g, list, Planes::of(&m.mode, 1, size), &[oh, ow], Filter::Nearest);
                (x, md)
            }
        });
        Ok((out, depth_t, conf_t, mix_t))
    }

    /// The backbone's stage-1 depth `[H/2, W/2]` of a view at network size
    /// (what the refinement heads read), with the head's depth and the
    /// confidence `[H, W]`: what a training cache keeps of a view.
    pub fn backbone_maps(&self, reference: &PreparedImage, sources: &[&PreparedImage]) -> Result<[HostTensor; 3]> {
        self.precompile(reference.original_size, sources.len())?;
        let g = &self.gpu;
        let mut list = CommandList::new();
        let srcs: Vec<&PreparedView> = sources.iter().map(|s| &s.view).collect();
        let submit = |l: &CommandList| g.submit(l);
        let out = self
            .net
            .record_view(g, &mut list, &reference.view, &srcs, &self.config.network, Some(&submit))?;
        g.submit(&list)?;
        let stage1 = out.stages[0]
            .depths
            .last()
            .ok_or_else(|| Error::Gpu("stage 1 produced no depth".into()))?;
        Ok([read(g, stage1)?, read(g, &out.depth)?, read(g, &out.confidence)?])
    }

    /// Convenience: prepares the images and runs one view.
    pub fn infer(&self, reference: &ImageInput, sources: &[ImageInput]) -> Result<ViewResult> {
        let shape = &reference.image.shape;
        if shape.len() == 3 {
            self.precompile((shape[1], shape[2]), sources.len())?;
        }
        let r = self.prepare(reference)?;
        let s: Vec<PreparedImage> = sources.iter().map(|x| self.prepare(x)).collect::<Result<_>>()?;
        let refs: Vec<&PreparedImage> = s.iter().collect();
        self.infer_view(&r, &refs, false)
    }

    /// Runs one view kernel group by kernel group, waiting after each, and
    /// returns (label, seconds, multiply-accumulates) per label. For benchmarks.
    pub fn profile_view(&self, reference: &PreparedImage, sources: &[&PreparedImage]) -> Result<Vec<(&'static str, f64, u64)>> {
        let mut list = CommandList::new();
        let srcs: Vec<&PreparedView> = sources.iter().map(|s| &s.view).collect();
        self.net
            .record_view(&self.gpu, &mut list, &reference.view, &srcs, &self.config.network, None)?;
        self.gpu.run_timed(&list)
    }

    /// Like `profile_view`, for FeatureNet on one image.
    pub fn profile_features(&self, reference: &PreparedImage) -> Result<Vec<(&'static str, f64, u64)>> {
        let mut list = CommandList::new();
        self.net.feature.record(&self.gpu, &mut list, &reference.view.image);
        self.gpu.run_timed(&list)
    }

    fn download_intermediates(&self, reference: &PreparedImage, out: &ViewTensors) -> Result<Vec<(String, HostTensor)>> {
        let g = &self.gpu;
        let mut v = Vec::new();
        for s in 1..=3 {
            v.push((
                format!("feature.stage{s}"),
                hwc_to_chw(reference.view.features.stage(s), &g.read(reference.view.features.stage(s))?),
            ));
        }
        for (i, so) in out.stages.iter().enumerate() {
            let s = i + 1;
            for (t, d) in so.depths.iter().enumerate() {
                v.push((format!("patchmatch{s}.iter{t}.depth"), read(g, d)?));
            }
            v.push((format!("patchmatch{s}.score"), read(g, &so.prob)?));
            v.push((format!("patchmatch{s}.view_weights"), read(g, &so.view_weights)?));
        }
        Ok(v)
    }
}

/// A fresh tensor of `shape` (its last two axes the plane) holding `input` resized with `filter`.
fn resized(g: &Gpu, list: &mut CommandList, input: Planes, shape: &[usize], filter: Filter) -> GpuTensor {
    let out = g.tensor(shape);
    let n = shape.len();
    record_resize_planes(g, list, input, &out, (shape[n - 2], shape[n - 1]), Resampling::write(filter));
    out
}

fn read(g: &Gpu, t: &GpuTensor) -> Result<HostTensor> {
    Ok(HostTensor::new(t.shape.clone(), g.read(t)?))
}

/// `[H, W, C]` device layout to the reference's `[C, H, W]`.
fn hwc_to_chw(t: &GpuTensor, data: &[f32]) -> HostTensor {
    let (h, w, c) = (t.shape[0], t.shape[1], t.shape[2]);
    let mut out = vec![0f32; data.len()];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                out[(ch * h + y) * w + x] = data[(y * w + x) * c + ch];
            }
        }
    }
    HostTensor::new(vec![c, h, w], out)
}
