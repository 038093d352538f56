//! A view too large for the device, run window by window (src/model/view_tiles.rs). Each
//! image's FeatureNet pyramid is computed once, in windows of its own, and kept on the host;
//! then each window of the reference and the crop of each source it sees are uploaded (image
//! and features), run as a view of their own, and the window's tile is pasted into full-size
//! maps on the host. Only one window's tensors are on the device at a time.

use super::{Engine, ImageInput, MixtureMaps, PreparedImage, ViewResult, checked_image_size, network_camera, round_to_8};
use crate::error::{Error, Result};
use crate::gpu::CommandList;
use crate::io::camera::Camera;
use crate::model::HeadKind;
use crate::model::featurenet::FeatureMaps;
use crate::model::network::PreparedView;
use crate::model::tiling::UNTILED_BYTES_PER_PX;
use crate::model::tiling::{feature_halo, plan_tiles};
use crate::model::view_tiles::{VIEW_HALO, ViewTilePlan, crop_camera, plan_view_tiles};
use crate::nn::rect::{Rect, copy_rect_cpu};
use crate::nn::resize::{Filter, cpu_resize};
use crate::tensor::HostTensor;

/// Device bytes a view holds per reference pixel at its peak, four sources included
/// (measured on lavapipe at 640×480: 790 with PatchmatchNet's head, 1,157 with DDL-MVS's).
pub const VIEW_BYTES_PER_PX: [(HeadKind, u64); 2] = [(HeadKind::PatchmatchNet, 800), (HeadKind::Ddl, 1200)];

/// Environment variable: run every view in windows of at most this many pixels a side
/// (tests and measurements).
pub const VIEW_TILE_ENV: &str = "DDLMVS_VIEW_TILE";

/// The smallest tile the planner picks by itself.
const MIN_VIEW_TILE: usize = 256;

impl Engine {
    fn view_bytes_per_px(&self) -> u64 {
        VIEW_BYTES_PER_PX.iter().find(|(h, _)| *h == self.head()).map_or(1200, |(_, b)| *b)
    }

    /// The tile side a view of network size `(h, w)` runs with, or `None` to run it whole:
    /// forced by [`VIEW_TILE_ENV`] / the config, or needed because its largest tensors would
    /// pass the device's binding limit or the view the memory budget the caller set. The
    /// side fills the budget (the device default when none is set).
    pub fn view_tile(&self, (h, w): (usize, usize)) -> Result<Option<usize>> {
        if let Some(t) = self.config.network.tiling.view_tile {
            return Ok(Some(t));
        }
        let px = (h * w) as u64;
        let set = self.config.network.tiling.max_gpu_bytes;
        let binding = self.gpu.max_binding_bytes();
        let needed = px * UNTILED_BYTES_PER_PX > binding || set.is_some_and(|b| px * self.view_bytes_per_px() > b);
        if !needed {
            return Ok(None);
        }
        let budget = set.unwrap_or_else(|| self.gpu.default_memory_budget());
        let window_px = (budget / self.view_bytes_per_px()).min(binding / UNTILED_BYTES_PER_PX);
        let side = ((window_px as f64).sqrt() as usize).saturating_sub(2 * VIEW_HALO) / 8 * 8;
        if side < MIN_VIEW_TILE {
            return Err(Error::MemoryBudget {
                needed: ((MIN_VIEW_TILE + 2 * VIEW_HALO).pow(2) as u64) * self.view_bytes_per_px(),
                budget,
            });
        }
        Ok(Some(side))
    }

    /// The windows [`Engine::infer_planned`] runs view `reference` (network size, rounded to
    /// 8 as it does) in, with `tile` as the largest tile.
    pub fn plan_tiled(&self, reference: &ImageInput, sources: &[ImageInput], tile: usize) -> Result<ViewTilePlan> {
        let size = network_size(reference, sources)?;
        let cams: Vec<Camera> = sources.iter().map(|x| at_network_size_camera(x, size)).collect();
        self.plan_fitting(&at_network_size_camera(reference, size), &cams, size, tile)
    }

    /// Runs one view in windows of at most `tile` pixels a side (see the module docs): the
    /// plan of [`Engine::plan_tiled`], run by [`Engine::infer_planned`].
    pub fn infer_tiled(
        &self,
        reference: &ImageInput,
        sources: &[ImageInput],
        tile: usize,
        progress: &dyn Fn(usize, usize),
    ) -> Result<ViewResult> {
        let plan = self.plan_tiled(reference, sources, tile)?;
        self.infer_planned(reference, sources, &plan, progress)
    }

    /// Runs one view in the windows of `plan` (from [`Engine::plan_tiled`] for these images);
    /// the sources must have the reference's size. The result is the whole view's, at its
    /// size. `progress(done, windows)` is called before each window and at the end.
    pub fn infer_planned(
        &self,
        reference: &ImageInput,
        sources: &[ImageInput],
        plan: &ViewTilePlan,
        progress: &dyn Fn(usize, usize),
    ) -> Result<ViewResult> {
        let size = network_size(reference, sources)?;
        let r = at_network_size(reference, size);
        let s: Vec<ImageInput> = sources.iter().map(|s| at_network_size(s, size)).collect();
        let ref_feats = self.host_features(&r, plan.tile)?;
        let src_feats = s.iter().map(|x| self.host_features(x, plan.tile)).collect::<Result<Vec<_>>>()?;
        let mut out = Assembled::new(size, self.head() == HeadKind::Ddl);
        for (i, t) in plan.tiles.iter().enumerate() {
            progress(i, plan.tiles.len());
            let window = self.upload_crop(&ref_feats, &r, t.tile.src, true);
            let crops: Vec<PreparedImage> = s
                .iter()
                .zip(&src_feats)
                .zip(&t.sources)
                .map(|((x, f), c)| self.upload_crop(f, x, *c, false))
                .collect();
            let refs: Vec<&PreparedImage> = crops.iter().collect();
            let res = self.infer_at(&window, &refs, false, Some((t.tile.src.x, t.tile.src.y, size.1)))?;
            out.paste(&res, t.tile.inner(), t.tile.out);
        }
        progress(plan.tiles.len(), plan.tiles.len());
        Ok(out.finish((reference.image.shape[1], reference.image.shape[2])))
    }
}

/// An image's FeatureNet pyramid on the host, `[H/2, W/2, 16]`, `[H/4, W/4, 32]`,
/// `[H/8, W/8, 64]` (the device layout), at an image size that is a multiple of 8.
struct HostFeatures {
    levels: [Vec<f32>; 3],
    size: (usize, usize),
}

const LEVEL_CHANNELS: [usize; 3] = [16, 32, 64];

/// Copies `r` (level pixels) of interleaved `[.., sw, c]` data into `[.., dw, c]` data at
/// `(ty, tx)`: [`copy_rect_cpu`] on one plane `c` times as wide.
fn copy_hwc(src: &[f32], sw: usize, r: Rect, dst: &mut [f32], dw: usize, (ty, tx): (usize, usize), c: usize) {
    let (sh, dh) = (src.len() / (sw * c), dst.len() / (dw * c));
    let from = Rect::new(r.y, r.x * c, r.h, r.w * c);
    copy_rect_cpu(src, (sh, sw * c), from, dst, (dh, dw * c), (ty, tx * c), 1);
}

impl Engine {
    /// FeatureNet on `x` (network size) in windows of about `tile` pixels with FeatureNet's
    /// halo, each window's interior kept: the whole image's features, bit for bit (their
    /// corners are aligned to 8, see src/model/tiling.rs).
    fn host_features(&self, x: &ImageInput, tile: usize) -> Result<HostFeatures> {
        let (h, w) = (x.image.shape[1], x.image.shape[2]);
        let mut levels: [Vec<f32>; 3] = std::array::from_fn(|l| vec![0f32; (h >> (l + 1)) * (w >> (l + 1)) * LEVEL_CHANNELS[l]]);
        let g = &self.gpu;
        for t in plan_tiles(h, w, tile, feature_halo()) {
            let crop = crop_planes(&x.image.data, 3, (h, w), t.src);
            let img = g.upload(&[3, t.src.h, t.src.w], &crop);
            let mut list = CommandList::new();
            let submit = |l: &CommandList| g.submit(l);
            let f = self
                .net
                .record_features(g, &mut list, &img, &self.config.network.tiling, Some(&submit))?;
            g.submit(&list)?;
            let inner = t.inner();
            for (l, level) in levels.iter_mut().enumerate() {
                let k = 1 << (l + 1);
                let data = g.read(&f.levels[l])?;
                let r = Rect::new(inner.y / k, inner.x / k, inner.h / k, inner.w / k);
                copy_hwc(&data, t.src.w / k, r, level, w / k, (t.out.y / k, t.out.x / k), LEVEL_CHANNELS[l]);
            }
        }
        Ok(HostFeatures { levels, size: (h, w) })
    }

    /// The crop `r` of an image (`with_image`: its pixels too, for the reference) as a
    /// prepared view: the features uploaded from `feats`, the camera moved.
    fn upload_crop(&self, feats: &HostFeatures, x: &ImageInput, r: Rect, with_image: bool) -> PreparedImage {
        let g = &self.gpu;
        let (h, w) = feats.size;
        let levels = std::array::from_fn(|l| {
            let (k, c) = (1 << (l + 1), LEVEL_CHANNELS[l]);
            let lr = Rect::new(r.y / k, r.x / k, r.h / k, r.w / k);
            let mut data = vec![0f32; lr.h * lr.w * c];
            copy_hwc(&feats.levels[l], w / k, lr, &mut data, lr.w, (0, 0), c);
            g.upload(&[lr.h, lr.w, c], &data)
        });
        let image = if with_image {
            g.upload(&[3, r.h, r.w], &crop_planes(&x.image.data, 3, (h, w), r))
        } else {
            // a source's pixels are not read, only its features
            g.tensor(&[3, 8, 8])
        };
        PreparedImage {
            view: PreparedView {
                image,
                features: FeatureMaps {
                    levels,
                    height: r.h,
                    width: r.w,
                },
                camera: crop_camera(&x.camera, r),
            },
            original_size: (r.h, r.w),
        }
    }
}

/// Bytes per source-crop pixel of its uploaded features (16, 32 and 64 channels at 1/2, 1/4
/// and 1/8 size), and of the largest of them (the 1/2-size level).
const CROP_BYTES_PER_PX: u64 = 28;
const CROP_LARGEST_PER_PX: u64 = 16;

impl Engine {
    /// The windows of at most `tile` pixels, made smaller until every source crop's features
    /// fit a binding and the window with its crops fits the budget: a crop spans the window's
    /// frustum between the depth bounds, so a wide depth range or baseline makes it large.
    fn plan_fitting(&self, r: &Camera, cams: &[Camera], size: (usize, usize), mut tile: usize) -> Result<ViewTilePlan> {
        let binding = self.gpu.max_binding_bytes();
        let budget = self
            .config
            .network
            .tiling
            .max_gpu_bytes
            .unwrap_or_else(|| self.gpu.default_memory_budget());
        loop {
            let plan = plan_view_tiles(r, cams, size, tile);
            let crop = (plan.source.0 * plan.source.1) as u64;
            let window = (plan.window.0 * plan.window.1) as u64;
            let memory = window * self.view_bytes_per_px() + cams.len() as u64 * crop * CROP_BYTES_PER_PX;
            let fits = crop * CROP_LARGEST_PER_PX <= binding && (memory <= budget || self.config.network.tiling.view_tile.is_some());
            if fits {
                return Ok(plan);
            }
            if tile <= MIN_VIEW_TILE {
                return Err(if crop * CROP_LARGEST_PER_PX > binding {
                    Error::DeviceLimit {
                        needed: crop * CROP_LARGEST_PER_PX,
                        limit: binding,
                    }
                } else {
                    Error::MemoryBudget { needed: memory, budget }
                });
            }
            tile = (tile * 3 / 4 / 8 * 8).max(MIN_VIEW_TILE);
        }
    }
}

/// The network size of a view: the reference's size rounded to 8, after checking every image
/// ([`checked_image_size`]) and that the sources have the reference's size.
fn network_size(reference: &ImageInput, sources: &[ImageInput]) -> Result<(usize, usize)> {
    let (oh, ow) = checked_image_size(&reference.image)?;
    for s in sources {
        if checked_image_size(&s.image)? != (oh, ow) {
            return Err(Error::Invalid(format!(
                "source image is {:?}, the reference {ow}x{oh}: all images of a view must have one size",
                s.image.shape
            )));
        }
    }
    Ok((round_to_8(oh), round_to_8(ow)))
}

/// `x`'s camera at the network size, its intrinsics scaled as the engine does.
fn at_network_size_camera(x: &ImageInput, size: (usize, usize)) -> Camera {
    network_camera(&x.camera, (x.image.shape[1], x.image.shape[2]), size)
}

/// `x` resized (bilinear) to the network size, with its intrinsics scaled as the engine does.
fn at_network_size(x: &ImageInput, (nh, nw): (usize, usize)) -> ImageInput {
    let (h, w) = (x.image.shape[1], x.image.shape[2]);
    if (h, w) == (nh, nw) {
        return x.clone();
    }
    let camera = at_network_size_camera(x, (nh, nw));
    let data = cpu_resize(&x.image.data, 3, (h, w), (nh, nw), Filter::Bilinear);
    ImageInput {
        image: HostTensor::new(vec![3, nh, nw], data),
        camera,
    }
}

/// The planes of `[C, H, W]` data inside `r` ([`copy_rect_cpu`]).
fn crop_planes(data: &[f32], c: usize, hw: (usize, usize), r: Rect) -> Vec<f32> {
    let mut out = vec![0f32; c * r.h * r.w];
    copy_rect_cpu(data, hw, r, &mut out, (r.h, r.w), (0, 0), c);
    out
}

/// The full-size maps of a tiled view, filled tile by tile.
struct Assembled {
    size: (usize, usize),
    depth: Vec<f32>,
    confidence: Vec<f32>,
    /// mu0, mu1, sigma0, sigma1, pi0, edge, mode_mask (DDL head).
    mixture: Option<[Vec<f32>; 7]>,
    peak: u64,
}

impl Assembled {
    fn new((h, w): (usize, usize), ddl: bool) -> Self {
        let n = h * w;
        Assembled {
            size: (h, w),
            depth: vec![0.0; n],
            confidence: vec![0.0; n],
            mixture: ddl.then(|| std::array::from_fn(|_| vec![0.0; n])),
            peak: 0,
        }
    }

    /// Copies `from` (in the window's maps) to `to` (in the view's).
    fn paste(&mut self, res: &ViewResult, from: Rect, to: Rect) {
        let window = (res.depth.shape[0], res.depth.shape[1]);
        let size = self.size;
        let copy = |src: &HostTensor, dst: &mut [f32]| copy_rect_cpu(&src.data, window, from, dst, size, (to.y, to.x), 1);
        copy(&res.depth, &mut self.depth);
        copy(&res.confidence, &mut self.confidence);
        if let (Some(all), Some(m)) = (self.mixture.as_mut(), &res.mixture) {
            for (dst, (_, src)) in all.iter_mut().zip(m.named()) {
                copy(src, dst);
            }
        }
        self.peak = self.peak.max(res.peak_gpu_bytes);
    }

    /// The maps at the view's own size `(oh, ow)` (resized back as the engine does: bilinear,
    /// confidence and mode mask nearest).
    fn finish(self, (oh, ow): (usize, usize)) -> ViewResult {
        let size = self.size;
        let back = |v: Vec<f32>, filter: Filter| {
            let data = if size == (oh, ow) {
                v
            } else {
                cpu_resize(&v, 1, size, (oh, ow), filter)
            };
            HostTensor::new(vec![oh, ow], data)
        };
        let mixture = self.mixture.map(|m| {
            let [mu0, mu1, sigma0, sigma1, pi0, edge, mode] = m;
            MixtureMaps {
                mu0: back(mu0, Filter::Bilinear),
                mu1: back(mu1, Filter::Bilinear),
                sigma0: back(sigma0, Filter::Bilinear),
                sigma1: back(sigma1, Filter::Bilinear),
                pi0: back(pi0, Filter::Bilinear),
                edge: back(edge, Filter::Bilinear),
                mode_mask: back(mode, Filter::Nearest),
            }
        });
        ViewResult {
            depth: back(self.depth, Filter::Bilinear),
            confidence: back(self.confidence, Filter::Nearest),
            mixture,
            tensors: Vec::new(),
            peak_gpu_bytes: self.peak,
        }
    }
}
