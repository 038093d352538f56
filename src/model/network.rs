//! PatchmatchNet for one reference view (SPEC 3.0): features are computed
//! elsewhere (once per image), then stages 3, 2, 1, refinement and confidence.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::io::camera::Camera;
use crate::model::ddl_head::{DDL_MARKER, DdlHead, MixtureTensors};
use crate::model::featurenet::{FeatureMaps, FeatureNet};
use crate::model::patchmatch::{Jitter, PatchMatchStage, STAGES, StageInputs, StageOutputs, StageUniforms};
use crate::model::projection::warp_rows;
use crate::model::refinement::{RefinementFront, ResidualHead};
use crate::model::weights::Weights;
use crate::nn::patchmatch_ops::{self as ops, PmParams, warp_bytes};
use crate::nn::resize::upsample_nearest_x2;

#[derive(Clone, Copy, Debug)]
pub struct NetworkConfig {
    /// Propagate at stage 3 iteration 1 (PatchmatchNet's published checkpoint: on;
    /// DDL-MVS / the paper version: off). SPEC 3.6. `Engine` sets it from
    /// `EngineConfig::stage3_propagation` or, when that is `None`, from the head.
    pub propagate_stage3_first: bool,
    pub jitter: Jitter,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            propagate_stage3_first: true,
            jitter: Jitter::Fixed(0.5),
        }
    }
}

/// Which refinement head runs after stage 1 (SPEC 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadKind {
    /// PatchmatchNet's residual refinement (SPEC 4.1).
    PatchmatchNet,
    /// DDL-MVS's mixture-density U-Net with edge output (SPEC 4.2).
    Ddl,
}

impl HeadKind {
    /// From the tensor names: DDL-MVS when its head is present.
    pub fn detect(w: &Weights) -> HeadKind {
        if w.contains(DDL_MARKER) {
            HeadKind::Ddl
        } else {
            HeadKind::PatchmatchNet
        }
    }

    /// The control flow the head's model was trained with (SPEC 3.6, 10.1):
    /// PatchmatchNet propagates at stage 3 iteration 1, DDL-MVS does not.
    pub fn propagate_stage3_first(self) -> bool {
        self == HeadKind::PatchmatchNet
    }

    pub fn name(self) -> &'static str {
        match self {
            HeadKind::PatchmatchNet => "patchmatchnet",
            HeadKind::Ddl => "ddl",
        }
    }
}

impl std::str::FromStr for HeadKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "patchmatchnet" | "pm" => Ok(HeadKind::PatchmatchNet),
            "ddl" | "ddlmvs" => Ok(HeadKind::Ddl),
            _ => Err(Error::Invalid(format!("unknown head `{s}` (patchmatchnet or ddl)"))),
        }
    }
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

/// Hands a recorded list over (e.g. submits it) between stages.
pub type Flush<'a> = &'a dyn Fn(&CommandList) -> Result<()>;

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
            let params = gpu.uniform(&PmParams::new(cam.depth_min, cam.depth_max, stage.cfg.interval_scale, fixed, seed).bytes());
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
        let front = self.front.record(gpu, list, &reference.image, depth1, &range);
        let (depth, mixture) = match &self.head {
            Head::Residual(h) => (h.record(gpu, list, &front, &range), None),
            Head::Ddl(h) => {
                let m = h.record(gpu, list, &front, &range);
                (m.depth.clone(), Some(m))
            }
        };
        let confidence = record_confidence(gpu, list, &outs[0].prob);
        Ok(ViewTensors {
            stages: outs,
            depth,
            confidence,
            mixture,
        })
    }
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
