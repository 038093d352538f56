//! PatchmatchNet for one reference view (SPEC 3.0): features are computed
//! elsewhere (once per image), then stages 3, 2, 1, refinement and confidence.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::io::camera::Camera;
use crate::model::featurenet::{FeatureMaps, FeatureNet};
use crate::model::geometry::warp_rows;
use crate::model::patchmatch::{Jitter, PatchMatchStage, StageOutputs, StageUniforms, STAGES};
use crate::nn::patchmatch_ops::{self as ops, warp_bytes, PmParams};
use crate::model::refinement::{ResidualHead, RefinementFront};
use crate::model::weights::Weights;
use crate::nn::resize::{record_resize, Filter};

#[derive(Clone, Copy, Debug)]
pub struct NetworkConfig {
    /// Propagate at stage 3 iteration 1 (PatchmatchNet's published checkpoint: on;
    /// DDL-MVS / the paper version: off). SPEC 3.6.
    pub propagate_stage3_first: bool,
    pub jitter: Jitter,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig { propagate_stage3_first: true, jitter: Jitter::Fixed(0.5) }
    }
}

pub struct PatchmatchNet {
    pub feature: FeatureNet,
    /// Index 0 = stage 1.
    pub stages: Vec<PatchMatchStage>,
    pub front: RefinementFront,
    pub residual: ResidualHead,
}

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
}

impl PatchmatchNet {
    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        let feature = FeatureNet::load(w, gpu)?;
        let stages = STAGES.iter().map(|c| PatchMatchStage::load(w, gpu, *c)).collect::<Result<Vec<_>>>()?;
        Ok(PatchmatchNet { feature, stages, front: RefinementFront::load(w, gpu)?, residual: ResidualHead::load(w, gpu)? })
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
        flush: Option<&dyn Fn(&CommandList) -> Result<()>>,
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
                let rows = warp_rows(cam, &src.camera, s)
                    .ok_or_else(|| Error::Invalid("reference projection matrix is singular".into()))?;
                warps.push(gpu.uniform(&warp_bytes(&rows, v as u32, v == 0)));
            }
            let uni = StageUniforms { params, warps };
            let src_feats: Vec<&GpuTensor> = sources.iter().map(|v| v.features.stage(s)).collect();
            let out = stage.record(
                gpu,
                list,
                reference.features.stage(s),
                &src_feats,
                &uni,
                prev.as_ref().map(|(d, v)| (d, v)),
                cfg.propagate_stage3_first,
            );
            if s > 1 {
                let (h, w) = (out.view_weights.shape[1], out.view_weights.shape[2]);
                let d = gpu.tensor(&[2 * h, 2 * w]);
                record_resize(list, out.depths.last().unwrap(), 1, (h, w), &d, (2 * h, 2 * w), Filter::Nearest, false);
                let nv = out.view_weights.shape[0];
                let vw = gpu.tensor(&[nv, 2 * h, 2 * w]);
                record_resize(list, &out.view_weights, nv, (h, w), &vw, (2 * h, 2 * w), Filter::Nearest, false);
                prev = Some((d, vw));
            }
            outs.push(out);
            flush_now(list)?;
        }
        outs.reverse(); // index 0 = stage 1
        let depth1 = outs[0].depths.last().unwrap();
        let range = range_uniform(gpu, cam);
        let front = self.front.record(gpu, list, &reference.image, depth1, &range);
        let depth = self.residual.record(gpu, list, &front, &range);
        let confidence = record_confidence(gpu, list, &outs[0].prob);
        Ok(ViewTensors { stages: outs, depth, confidence })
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
    ops::record_confidence(list, prob, &half);
    let full = gpu.tensor(&[2 * h, 2 * w]);
    record_resize(list, &half, 1, (h, w), &full, (2 * h, 2 * w), Filter::Nearest, false);
    full
}
