//! Learned PatchMatch, stages 3 -> 2 -> 1 (SPEC 3): hypotheses, adaptive
//! propagation, adaptive evaluation with fused warping, regression.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::model::weights::Weights;
use crate::nn::conv::View;
use crate::nn::patchmatch_ops::{self as ops, PmShape};
use crate::nn::{ConvKind, GpuConv};

/// Hyper-parameters of one stage (SPEC 3.1).
#[derive(Clone, Copy, Debug)]
pub struct StageConfig {
    pub stage: usize,
    pub channels: usize,
    pub groups: usize,
    pub iterations: usize,
    /// Perturbation samples N_s.
    pub samples: usize,
    pub interval_scale: f32,
    /// Propagation range / dilation d_s; evaluation base dilation is d_s - 1.
    pub range: usize,
    pub prop_neighbors: usize,
}

pub const STAGES: [StageConfig; 3] = [
    StageConfig {
        stage: 1,
        channels: 16,
        groups: 4,
        iterations: 1,
        samples: 8,
        interval_scale: 0.005,
        range: 6,
        prop_neighbors: 0,
    },
    StageConfig {
        stage: 2,
        channels: 32,
        groups: 8,
        iterations: 2,
        samples: 8,
        interval_scale: 0.0125,
        range: 4,
        prop_neighbors: 8,
    },
    StageConfig {
        stage: 3,
        channels: 64,
        groups: 8,
        iterations: 2,
        samples: 16,
        interval_scale: 0.025,
        range: 2,
        prop_neighbors: 16,
    },
];

/// Stratified samples of the random initialisation (stage 3, iteration 1).
pub const INIT_SAMPLES: usize = 48;

/// How the stratified initialisation places its sample inside each stratum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Jitter {
    /// Every draw fixed (0.5 = stratum middle, the references' setting).
    Fixed(f32),
    /// Seeded pseudo-random draws (a hash of seed, pixel and sample).
    Seeded(u32),
}

/// One stage's learned modules, on the device.
pub struct PatchMatchStage {
    pub cfg: StageConfig,
    propa_conv: Option<GpuConv>,
    eval_conv: GpuConv,
    feature_weight_mlp: Arc<GpuBuffer>,
    similarity_mlp: Arc<GpuBuffer>,
    pixel_wise_mlp: Option<Arc<GpuBuffer>>,
}

/// What a stage returns: the depth after every iteration, the last probability
/// volume and the view weights it used.
pub struct StageOutputs {
    /// Hypotheses of every iteration (for inspection and dumps).
    pub hypotheses: Vec<GpuTensor>,
    /// Propagation offsets (stages 3, 2) and evaluation offsets of the stage.
    pub prop_offsets: Option<GpuTensor>,
    pub eval_offsets: GpuTensor,
    pub depths: Vec<GpuTensor>,
    pub prob: GpuTensor,
    pub view_weights: GpuTensor,
}

/// Per-view inputs of a stage that live in uniform buffers.
pub struct StageUniforms {
    /// `PmParams` of the reference view at this stage.
    pub params: Arc<GpuBuffer>,
    /// One warp block per source view: `[R | t]` rows, then (index, first).
    pub warps: Vec<Arc<GpuBuffer>>,
}

impl PatchMatchStage {
    pub fn load(w: &Weights, gpu: &Gpu, cfg: StageConfig) -> Result<Self> {
        let p = format!("patchmatch_{}", cfg.stage);
        let (c, g, d) = (cfg.channels, cfg.groups, cfg.range);
        let dilated = ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: d,
            dil: d,
        };
        let propa_conv = if cfg.prop_neighbors > 0 {
            Some(
                w.conv(&format!("{p}.propa_conv"), c, 2 * cfg.prop_neighbors, dilated, true)?
                    .to_gpu(gpu),
            )
        } else {
            None
        };
        let eval_conv = w.conv(&format!("{p}.eval_conv"), c, 18, dilated, true)?.to_gpu(gpu);
        let feature_weight_mlp = w.mlp(&format!("{p}.feature_weight_net"), g, "similarity")?.to_gpu(gpu);
        let similarity_mlp = w.mlp(&format!("{p}.evaluation.similarity_net"), g, "similarity")?.to_gpu(gpu);
        let pixel_wise_mlp = if cfg.stage == 3 {
            Some(w.mlp(&format!("{p}.evaluation.pixel_wise_net"), g, "conv2")?.to_gpu(gpu))
        } else {
            None
        };
        Ok(PatchMatchStage {
            cfg,
            propa_conv,
            eval_conv,
            feature_weight_mlp,
            similarity_mlp,
            pixel_wise_mlp,
        })
    }

    /// Records the stage. `prev` is the upsampled (depth, view weights) of the
    /// coarser stage; `None` at stage 3, where the view weights are computed.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        ref_feat: &GpuTensor,
        src_feats: &[&GpuTensor],
        uni: &StageUniforms,
        prev: Option<(&GpuTensor, &GpuTensor)>,
        propagate_first: bool,
    ) -> StageOutputs {
        let cfg = self.cfg;
        let (h, w) = (ref_feat.shape[0], ref_feat.shape[1]);
        let shape = PmShape {
            h,
            w,
            c: cfg.channels,
            g: cfg.groups,
        };
        let ed = cfg.range - 1;

        // Set-up: offsets and feature weights, shared by all iterations.
        let prop_offsets = self.propa_conv.as_ref().map(|conv| {
            let t = gpu.tensor(&[2 * cfg.prop_neighbors, h, w]);
            conv.record(gpu, list, View::hwc(ref_feat), h, w, View::chw(&t));
            t
        });
        let eval_offsets = gpu.tensor(&[18, h, w]);
        self.eval_conv
            .record(gpu, list, View::hwc(ref_feat), h, w, View::chw(&eval_offsets));
        let fw = gpu.tensor(&[9, h, w]);
        ops::record_feature_weights(gpu, list, ref_feat, &eval_offsets, &self.feature_weight_mlp, &fw, shape, ed);

        let mut depth: Option<GpuTensor> = prev.map(|(d, _)| d.clone());
        let mut view_weights: Option<GpuTensor> = prev.map(|(_, v)| v.clone());
        let mut depths = Vec::new();
        let mut hypotheses = Vec::new();
        let mut prob = None;
        for iter in 0..cfg.iterations {
            let init = depth.is_none();
            let ns = if init { INIT_SAMPLES } else { cfg.samples };
            let last_of_stage1 = cfg.stage == 1 && iter + 1 == cfg.iterations;
            let p = if (init && !propagate_first) || last_of_stage1 {
                0
            } else {
                cfg.prop_neighbors
            };
            let nh = ns + p;

            // (a, b) hypotheses with propagation.
            let hyp = gpu.tensor(&[nh, h, w]);
            ops::record_hypotheses(
                gpu,
                list,
                &uni.params,
                depth.as_ref(),
                prop_offsets.as_ref(),
                &hyp,
                shape,
                ns,
                cfg.range,
            );

            // (d3) pixel-wise view weights, once, at the first iteration of stage 3.
            // That pass keeps each view's correlations, so this iteration's
            // aggregation (d4) is a weighted sum instead of a second warp.
            let agg = gpu.tensor(&[cfg.groups, nh, h, w]);
            let vw = match &view_weights {
                Some(vw) => {
                    // (d1, d2, d4) fused warping + correlation + weighted accumulation.
                    for (v, src) in src_feats.iter().enumerate() {
                        ops::record_warp_accumulate(gpu, list, &uni.warps[v], ref_feat, src, &hyp, vw, &agg, shape);
                    }
                    vw.clone()
                }
                None => {
                    let vw = gpu.tensor(&[src_feats.len(), h, w]);
                    let mlp = self.pixel_wise_mlp.as_ref().expect("view weights are computed at stage 3");
                    let sims: Vec<GpuTensor> = src_feats.iter().map(|_| gpu.tensor(&[cfg.groups, nh, h, w])).collect();
                    for (v, src) in src_feats.iter().enumerate() {
                        ops::record_view_weight(gpu, list, &uni.warps[v], ref_feat, src, &hyp, mlp, &vw, &sims[v], shape);
                    }
                    for (v, sim) in sims.iter().enumerate() {
                        ops::record_accumulate(gpu, list, &uni.warps[v], sim, &vw, &agg, shape);
                    }
                    view_weights = Some(vw.clone());
                    vw
                }
            };
            let vw = &vw;
            // (d5) similarity MLP; (c, d6-d8) depth weights, spatial aggregation, softmax, regression.
            let cost = gpu.tensor(&[nh, h, w]);
            ops::record_similarity(gpu, list, &agg, vw, &self.similarity_mlp, &cost, shape);
            let pr = gpu.tensor(&[nh, h, w]);
            let d = gpu.tensor(&[h, w]);
            ops::record_score(
                gpu,
                list,
                &uni.params,
                &hyp,
                &cost,
                &fw,
                &eval_offsets,
                &pr,
                &d,
                shape,
                ed,
                cfg.interval_scale,
                last_of_stage1,
            );
            depths.push(d.clone());
            hypotheses.push(hyp);
            depth = Some(d);
            prob = Some(pr);
        }
        StageOutputs {
            hypotheses,
            prop_offsets,
            eval_offsets,
            depths,
            prob: prob.unwrap(),
            view_weights: view_weights.unwrap(),
        }
    }
}
