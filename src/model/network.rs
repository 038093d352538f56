//! PatchmatchNet for one reference view (SPEC 3.0): features are computed
//! elsewhere (once per image), then stages 3, 2, 1, refinement and confidence.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::io::camera::Camera;
use crate::model::ddl_head::{DDL_MARKER, DdlHead, MixtureTensors};
use crate::model::featurenet::{FeatureMaps, FeatureNet};
pub use crate::model::head_layers::HeadKind;
use crate::model::patchmatch::{Jitter, PatchMatchStage, STAGES, StageInputs, StageOutputs, StageUniforms};
use crate::model::projection::warp_rows;
use crate::model::refinement::{RefinementFront, ResidualHead};
use crate::model::tiling::{NoFit, Tile, TileBudget, TilePlan, plan_features, plan_refinement};
use crate::model::weights::Weights;
use crate::nn::patchmatch_ops::{self as ops, PmParams, warp_bytes};
use crate::nn::rect::{PlaneSet, RectCopy, record_copy_rect, record_crop};
use crate::nn::resize::upsample_nearest_x2;

#[derive(Clone, Copy, Debug)]
pub struct NetworkConfig {
    /// Propagate at stage 3 iteration 1 (PatchmatchNet's published checkpoint: on;
    /// DDL-MVS / the paper version: off). SPEC 3.6. `Engine` sets it from
    /// `EngineConfig::stage3_propagation` or, when that is `None`, from the head.
    pub propagate_stage3_first: bool,
    pub jitter: Jitter,
    /// How FeatureNet and the full-resolution refinement are tiled (src/model/tiling.rs).
    pub tiling: TilingConfig,
    /// For a window of a view run in windows: its corner `(x, y)` and the view's width, in
    /// image pixels, so that seeded draws are the whole view's (src/engine/tiled.rs).
    pub window: Option<(usize, usize, usize)>,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            propagate_stage3_first: true,
            jitter: Jitter::Fixed(0.5),
            tiling: TilingConfig::default(),
            window: None,
        }
    }
}

/// When FeatureNet and the refinement (front end + head) run in tiles: by default only
/// when the whole image would exceed the binding limit or the memory budget.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TilingConfig {
    /// Tiles of at most this many pixels a side whatever fits (tests; `DDLMVS_TILE`).
    pub tile: Option<usize>,
    /// Device bytes a view may hold (`--max-gpu-memory`), a bound; `None`:
    /// [`Gpu::default_memory_budget`] as a target (see `plan_within`).
    pub max_gpu_bytes: Option<u64>,
    /// Run every view in windows of at most this many pixels a side, PatchMatch included
    /// (tests; `DDLMVS_VIEW_TILE`; src/model/view_tiles.rs). `None`: only views that need it.
    pub view_tile: Option<usize>,
}

/// The loaded refinement head.
pub enum Head {
    Residual(ResidualHead),
    Ddl(DdlHead),
}

impl Head {
    pub fn kind(&self) -> HeadKind {
        match self {
            Head::Residual(_) => HeadKind::PatchmatchNet,
            Head::Ddl(_) => HeadKind::Ddl,
        }
    }
}

pub struct PatchmatchNet {
    pub feature: FeatureNet,
    /// Index 0 = stage 1.
    pub stages: Vec<PatchMatchStage>,
    pub front: RefinementFront,
    pub head: Head,
}

pub use crate::model::tiling::Flush;

/// One image ready for the network: at a size that is a multiple of 8, with
/// its features and its camera scaled to that size.
pub struct PreparedView {
    pub image: GpuTensor,
    pub features: FeatureMaps,
    pub camera: Camera,
}

/// Device tensors a view run leaves behind; the engine downloads what it needs.
pub struct ViewTensors {
    /// Per stage (index 0 = stage 1).
    pub stages: Vec<StageOutputs>,
    pub depth: GpuTensor,
    pub confidence: GpuTensor,
    /// The DDL head's mixture (its `depth` is `depth`); `None` for PatchmatchNet's head.
    pub mixture: Option<MixtureTensors>,
}

impl PatchmatchNet {
    /// Loads the network with the head the tensor names call for.
    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        Self::load_with_head(w, gpu, None)
    }

    /// Loads the network with `head`, or the detected one when `None`. A forced
    /// head whose weights are missing is an error naming the missing tensor.
    pub fn load_with_head(w: &Weights, gpu: &Gpu, head: Option<HeadKind>) -> Result<Self> {
        let kind = head.unwrap_or_else(|| HeadKind::detect(w));
        let head = match kind {
            HeadKind::PatchmatchNet => Head::Residual(ResidualHead::load(w, gpu).map_err(|e| for_head(e, kind))?),
            HeadKind::Ddl => {
                if !w.contains(DDL_MARKER) {
                    return Err(Error::tensor(
                        DDL_MARKER,
                        "missing from the weights file: the ddl head needs a DDL-MVS checkpoint (upsample_net.mlpconv*, mlpdeconv*, mlpconvOut)",
                    ));
                }
                Head::Ddl(DdlHead::load(w, gpu).map_err(|e| for_head(e, kind))?)
            }
        };
        let feature = FeatureNet::load(w, gpu)?;
        let stages = STAGES
            .iter()
            .map(|c| PatchMatchStage::load(w, gpu, *c))
            .collect::<Result<Vec<_>>>()?;
        Ok(PatchmatchNet {
            feature,
            stages,
            front: RefinementFront::load(w, gpu)?,
            head,
        })
    }

    pub fn head_kind(&self) -> HeadKind {
        self.head.kind()
    }

    /// Records the network for `reference` against `sources` (all of one size).
    /// With `flush`, the list is handed over (e.g. submitted) and emptied after
    /// every stage, so a stage's scratch buffers return to the pool before the
    /// next stage allocates: peak memory is that of the largest stage.
    pub fn record_view(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        reference: &PreparedView,
        sources: &[&PreparedView],
        cfg: &NetworkConfig,
        flush: Option<Flush>,
    ) -> Result<ViewTensors> {
        let flush_now = |list: &mut CommandList| -> Result<()> {
            if let Some(f) = flush {
                f(list)?;
                list.dispatches.clear();
            }
            Ok(())
        };
        if sources.is_empty() {
            return Err(Error::Invalid("a reference view needs at least one source view".into()));
        }
        let cam = &reference.camera;
        let mut prev: Option<(GpuTensor, GpuTensor)> = None;
        let mut outs: Vec<StageOutputs> = Vec::new();
        for s in [3usize, 2, 1] {
            let stage = &self.stages[s - 1];
            let (fixed, seed) = match cfg.jitter {
                Jitter::Fixed(u) => (Some(u), 0),
                Jitter::Seeded(s) => (None, s),
            };
            let window = cfg.window.map(|(x, y, w)| ((x >> s) as u32, (y >> s) as u32, (w >> s) as u32));
            let prm = PmParams::new(cam.depth_min, cam.depth_max, stage.cfg.interval_scale, fixed, seed).in_window(window);
            let params = gpu.uniform(&prm.bytes());
            let mut warps = Vec::new();
            for (v, src) in sources.iter().enumerate() {
                let rows =
                    warp_rows(cam, &src.camera, s).ok_or_else(|| Error::Invalid("reference projection matrix is singular".into()))?;
                warps.push(gpu.uniform(&warp_bytes(&rows, v as u32, v == 0)));
            }
            let uni = StageUniforms { params, warps };
            let src_feats: Vec<&GpuTensor> = sources.iter().map(|v| v.features.stage(s)).collect();
            let inputs = StageInputs {
                ref_feat: reference.features.stage(s),
                src_feats: &src_feats,
                uni: &uni,
                prev: prev.as_ref().map(|(d, v)| (d, v)),
                propagate_first: cfg.propagate_stage3_first,
            };
            let out = stage.record(gpu, list, &inputs);
            if s > 1 {
                let d = upsample_nearest_x2(gpu, list, out.depths.last().unwrap());
                prev = Some((d, upsample_nearest_x2(gpu, list, &out.view_weights)));
            }
            outs.push(out);
            flush_now(list)?;
        }
        outs.reverse(); // index 0 = stage 1
        let depth1 = outs[0].depths.last().unwrap();
        let range = range_uniform(gpu, cam);
        let size = (reference.image.shape[1], reference.image.shape[2]);
        let plan = self.refinement_plan(gpu, size, &cfg.tiling)?;
        let refine = RefineInputs {
            image: &reference.image,
            depth1,
            range: &range,
        };
        let (depth, mixture) = self.record_refinement(gpu, list, &refine, &plan, flush)?;
        let confidence = record_confidence(gpu, list, &outs[0].prob);
        Ok(ViewTensors {
            stages: outs,
            depth,
            confidence,
            mixture,
        })
    }

    /// The refinement's plan for a view of `size` under `cfg`, from the device's binding
    /// limit and the memory budget less what the device holds now. An error names what
    /// the smallest tiles would need.
    pub fn refinement_plan(&self, gpu: &Gpu, size: (usize, usize), cfg: &TilingConfig) -> Result<TilePlan> {
        plan_within(gpu, cfg, |b| plan_refinement(self.head_kind(), size, b, cfg.tile))
    }

    /// FeatureNet on a planar `[3, H, W]` image, on the whole image or window by window
    /// ([`plan_features`] under `cfg`), handing the list to `flush` after each window.
    pub fn record_features(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        image: &GpuTensor,
        cfg: &TilingConfig,
        flush: Option<Flush>,
    ) -> Result<FeatureMaps> {
        let size = (image.shape[1], image.shape[2]);
        match plan_within(gpu, cfg, |b| plan_features(size, b, cfg.tile))? {
            TilePlan::Whole => Ok(self.feature.record(gpu, list, image)),
            TilePlan::Tiled { tiles, .. } => self.feature.record_tiled(gpu, list, image, &tiles, flush),
        }
    }

    /// Records the front end and the head on the whole image or tile by tile (`plan`),
    /// handing the list to `flush` after each tile: (depth, mixture).
    pub fn record_refinement(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        x: &RefineInputs,
        plan: &TilePlan,
        flush: Option<Flush>,
    ) -> Result<(GpuTensor, Option<MixtureTensors>)> {
        let tiles = match plan {
            TilePlan::Whole => return Ok(self.record_refinement_whole(gpu, list, x)),
            TilePlan::Tiled { tiles, .. } => tiles,
        };
        let (h, w) = (x.image.shape[1], x.image.shape[2]);
        let depth = gpu.tensor(&[h, w]);
        let mixture = matches!(self.head, Head::Ddl(_)).then(|| MixtureTensors {
            depth: depth.clone(),
            mixture: gpu.tensor(&[6, h, w]),
            mode: gpu.tensor(&[h, w]),
        });
        for t in tiles {
            let crop = RefineInputs {
                image: &record_crop(gpu, list, TILE_LABEL, PlaneSet::of(x.image, (h, w)), 3, t.src),
                depth1: &record_crop(
                    gpu,
                    list,
                    TILE_LABEL,
                    PlaneSet::of(x.depth1, (h / 2, w / 2)),
                    1,
                    t.src.scaled_down(2),
                ),
                range: x.range,
            };
            let (td, tm) = self.record_refinement_whole(gpu, list, &crop);
            paste(gpu, list, t, &td, &depth, 1);
            if let (Some(m), Some(tm)) = (&mixture, tm) {
                paste(gpu, list, t, &tm.mixture, &m.mixture, 6);
                paste(gpu, list, t, &tm.mode, &m.mode, 1);
            }
            if let Some(f) = flush {
                f(list)?;
                list.dispatches.clear();
            }
        }
        Ok((depth, mixture))
    }

    /// The front end and the head on `x` at once: (depth, mixture).
    fn record_refinement_whole(&self, gpu: &Gpu, list: &mut CommandList, x: &RefineInputs) -> (GpuTensor, Option<MixtureTensors>) {
        let front = self.front.record(gpu, list, x.image, x.depth1, x.range);
        match &self.head {
            Head::Residual(h) => (h.record(gpu, list, &front, x.range), None),
            Head::Ddl(h) => {
                let m = h.record(gpu, list, &front, x.range);
                (m.depth.clone(), Some(m))
            }
        }
    }
}

/// The device's binding limit and what is left of the budget of `cfg` (or the device's
/// default), and the budget itself. When the device holds more than the budget, live and
/// pooled buffers together, the pool's free buffers are destroyed first.
fn budget_now(gpu: &Gpu, cfg: &TilingConfig) -> (TileBudget, u64) {
    let total = cfg.max_gpu_bytes.unwrap_or_else(|| gpu.default_memory_budget());
    if gpu.created_bytes() > total {
        // buffers kept for reuse count against the device too
        gpu.release_pooled();
    }
    let budget = TileBudget {
        binding: gpu.max_binding_bytes(),
        memory: total.saturating_sub(gpu.live_bytes()),
    };
    (budget, total)
}

/// `plan` under the device's limits and the memory budget of `cfg`. A budget the caller
/// set is a bound: a pass that fits it in no tiles is an error. The default budget is a
/// target: such a pass takes the plan that fits the binding limit alone (a list recorded
/// without flushes holds every stage at once and may pass it).
fn plan_within(gpu: &Gpu, cfg: &TilingConfig, plan: impl Fn(TileBudget) -> Result<TilePlan, NoFit>) -> Result<TilePlan> {
    let (budget, total) = budget_now(gpu, cfg);
    let n = match plan(budget) {
        Ok(p) => return Ok(p),
        Err(n) => n,
    };
    if n.largest > budget.binding {
        return Err(Error::DeviceLimit {
            needed: n.largest,
            limit: budget.binding,
        });
    }
    if cfg.max_gpu_bytes.is_none() {
        let unbounded = TileBudget {
            memory: u64::MAX,
            ..budget
        };
        return plan(unbounded).map_err(|n| Error::DeviceLimit {
            needed: n.largest,
            limit: budget.binding,
        });
    }
    Err(Error::MemoryBudget {
        needed: n.memory + gpu.live_bytes(),
        budget: total,
    })
}

/// Timing label of the crops and pastes of a tiled refinement.
pub const TILE_LABEL: &str = "tile";

/// What the refinement reads: the image `[3, H, W]`, the stage-1 depth `[H/2, W/2]` and
/// the uniform (dmin, dmax - dmin).
pub struct RefineInputs<'a> {
    pub image: &'a GpuTensor,
    pub depth1: &'a GpuTensor,
    pub range: &'a Arc<GpuBuffer>,
}

/// Pastes the interior of tile `t` (`c` planes of the window `part`) into `full`.
fn paste(gpu: &Gpu, list: &mut CommandList, t: &Tile, part: &GpuTensor, full: &GpuTensor, c: usize) {
    let n = full.shape.len();
    let hw = (full.shape[n - 2], full.shape[n - 1]);
    let copy = RectCopy {
        src: PlaneSet::of(part, (t.src.h, t.src.w)),
        from: t.inner(),
        dst: PlaneSet::of(full, hw),
        to: (t.out.y, t.out.x),
        c,
    };
    record_copy_rect(gpu, list, TILE_LABEL, copy);
}

/// Adds which head needed a missing or mis-shaped tensor.
fn for_head(e: Error, kind: HeadKind) -> Error {
    match e {
        Error::Tensor { name, message } => Error::Tensor {
            name,
            message: format!("{message} (needed by the {} head)", kind.name()),
        },
        e => e,
    }
}

/// Uniform (dmin, dmax - dmin) for the refinement kernels.
pub fn range_uniform(gpu: &Gpu, cam: &Camera) -> Arc<GpuBuffer> {
    let v = [cam.depth_min, cam.depth_max - cam.depth_min, 0.0, 0.0];
    gpu.uniform(bytemuck::cast_slice(&v))
}

/// Photometric confidence from the stage-1 probability volume, nearest x2 to full size.
pub fn record_confidence(gpu: &Gpu, list: &mut CommandList, prob: &GpuTensor) -> GpuTensor {
    let (h, w) = (prob.shape[1], prob.shape[2]);
    let half = gpu.tensor(&[h, w]);
    ops::record_confidence(gpu, list, prob, &half);
    upsample_nearest_x2(gpu, list, &half)
}
