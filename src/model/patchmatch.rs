//! Learned PatchMatch, stages 3 -> 2 -> 1 (SPEC 3): hypotheses, adaptive
//! propagation, adaptive evaluation with fused warping, regression.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::model::weights::Weights;
use crate::nn::conv::View;
use crate::nn::patchmatch_ops::{self as ops, EvalOffsets, HypothesisInputs, PmShape, Regression, ScoreInputs, ScoreOutputs, WarpView};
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

    /// Records the stage.
    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, inp: &StageInputs) -> StageOutputs {
        let cfg = self.cfg;
        let ref_feat = inp.ref_feat;
        let (h, w) = (ref_feat.shape[0], ref_feat.shape[1]);
        let shape = PmShape {
            h,
            w,
            c: cfg.channels,
            g: cfg.groups,
        };
        let setup = self.record_setup(gpu, list, inp, shape);
        let mut depth: Option<GpuTensor> = inp.prev.map(|(d, _)| d.clone());
        let mut view_weights: Option<GpuTensor> = inp.prev.map(|(_, v)| v.clone());
        let (mut depths, mut hypotheses, mut prob) = (Vec::new(), Vec::new(), None);
        for iter in 0..cfg.iterations {
            let it = Iteration {
                init: depth.is_none(),
                last_of_stage1: cfg.stage == 1 && iter + 1 == cfg.iterations,
            };
            let hyp = self.record_hypotheses(gpu, list, inp, &setup, depth.as_ref(), it);
            let nh = hyp.shape[0];
            let agg = gpu.tensor(&[cfg.groups, nh, h, w]);
            let vw = match &view_weights {
                // (d1, d2, d4) fused warping + correlation + weighted accumulation.
                Some(vw) => {
                    for (v, src) in inp.src_feats.iter().enumerate() {
                        let view = warp_view(inp, v, src, &hyp);
                        ops::record_warp_accumulate(gpu, list, &view, vw, &agg, shape);
                    }
                    vw.clone()
                }
                None => {
                    let vw = self.record_view_weights(gpu, list, inp, &hyp, &agg, shape);
                    view_weights = Some(vw.clone());
                    vw
                }
            };
            let (pr, d) = self.record_score(
                gpu,
                list,
                &setup,
                Scored {
                    hyp: &hyp,
                    agg: &agg,
                    vw: &vw,
                },
                it,
                shape,
            );
            depths.push(d.clone());
            hypotheses.push(hyp);
            depth = Some(d);
            prob = Some(pr);
        }
        StageOutputs {
            hypotheses,
            prop_offsets: setup.prop_offsets,
            eval_offsets: setup.eval_offsets,
            depths,
            prob: prob.unwrap(),
            view_weights: view_weights.unwrap(),
        }
    }

    /// Set-up: offsets and feature weights, shared by all iterations.
    fn record_setup(&self, gpu: &Gpu, list: &mut CommandList, inp: &StageInputs, shape: PmShape) -> Setup {
        let (ref_feat, (h, w)) = (inp.ref_feat, (shape.h, shape.w));
        let prop_offsets = self.propa_conv.as_ref().map(|conv| {
            let t = gpu.tensor(&[2 * self.cfg.prop_neighbors, h, w]);
            conv.record(gpu, list, View::hwc(ref_feat), h, w, View::chw(&t));
            t
        });
        let eval_offsets = gpu.tensor(&[18, h, w]);
        self.eval_conv
            .record(gpu, list, View::hwc(ref_feat), h, w, View::chw(&eval_offsets));
        let fw = gpu.tensor(&[9, h, w]);
        let eval = EvalOffsets {
            offsets: &eval_offsets,
            dilation: self.cfg.range - 1,
        };
        ops::record_feature_weights(gpu, list, ref_feat, eval, &self.feature_weight_mlp, &fw, shape);
        Setup {
            params: inp.uni.params.clone(),
            prop_offsets,
            eval_offsets,
            fw,
        }
    }

    /// (a, b) hypotheses with propagation, into a fresh `[NH, H, W]` tensor.
    fn record_hypotheses(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        inp: &StageInputs,
        setup: &Setup,
        depth: Option<&GpuTensor>,
        it: Iteration,
    ) -> GpuTensor {
        let cfg = self.cfg;
        let ns = if it.init { INIT_SAMPLES } else { cfg.samples };
        let p = if (it.init && !inp.propagate_first) || it.last_of_stage1 {
            0
        } else {
            cfg.prop_neighbors
        };
        let (h, w) = (inp.ref_feat.shape[0], inp.ref_feat.shape[1]);
        let hyp = gpu.tensor(&[ns + p, h, w]);
        let hi = HypothesisInputs {
            params: &setup.params,
            prev_depth: depth,
            prop_offsets: setup.prop_offsets.as_ref(),
            samples: ns,
            prop_dilation: cfg.range,
        };
        let shape = PmShape {
            h,
            w,
            c: cfg.channels,
            g: cfg.groups,
        };
        ops::record_hypotheses(gpu, list, &hi, &hyp, shape);
        hyp
    }

    /// (d3) pixel-wise view weights, once, at the first iteration of stage 3.
    /// That pass keeps each view's correlations, so this iteration's
    /// aggregation (d4) is a weighted sum instead of a second warp.
    fn record_view_weights(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        inp: &StageInputs,
        hyp: &GpuTensor,
        agg: &GpuTensor,
        shape: PmShape,
    ) -> GpuTensor {
        let (nh, h, w) = (hyp.shape[0], shape.h, shape.w);
        let vw = gpu.tensor(&[inp.src_feats.len(), h, w]);
        let mlp = self.pixel_wise_mlp.as_ref().expect("view weights are computed at stage 3");
        let sims: Vec<GpuTensor> = inp.src_feats.iter().map(|_| gpu.tensor(&[self.cfg.groups, nh, h, w])).collect();
        for (v, src) in inp.src_feats.iter().enumerate() {
            ops::record_view_weight(gpu, list, &warp_view(inp, v, src, hyp), mlp, &vw, &sims[v], shape);
        }
        for (v, sim) in sims.iter().enumerate() {
            ops::record_accumulate(gpu, list, &inp.uni.warps[v], sim, &vw, agg, shape);
        }
        vw
    }

    /// (d5) similarity MLP; (c, d6-d8) depth weights, spatial aggregation,
    /// softmax, regression. Returns (prob, depth).
    fn record_score(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        setup: &Setup,
        t: Scored,
        it: Iteration,
        shape: PmShape,
    ) -> (GpuTensor, GpuTensor) {
        let (nh, h, w) = (t.hyp.shape[0], shape.h, shape.w);
        let cost = gpu.tensor(&[nh, h, w]);
        ops::record_similarity(gpu, list, t.agg, t.vw, &self.similarity_mlp, &cost, shape);
        let pr = gpu.tensor(&[nh, h, w]);
        let d = gpu.tensor(&[h, w]);
        let inputs = ScoreInputs {
            hyp: t.hyp,
            cost: &cost,
            fw: &setup.fw,
            eval: EvalOffsets {
                offsets: &setup.eval_offsets,
                dilation: self.cfg.range - 1,
            },
        };
        let reg = Regression {
            sigma: self.cfg.interval_scale,
            inverse: it.last_of_stage1,
        };
        ops::record_score(
            gpu,
            list,
            &setup.params,
            &inputs,
            reg,
            &ScoreOutputs { prob: &pr, depth: &d },
            shape,
        );
        (pr, d)
    }
}

/// What a stage reads: the reference and source features (`[H, W, C]`),
/// the uniforms, and `prev`, the upsampled (depth, view weights) of the
/// coarser stage (`None` at stage 3, where the view weights are computed).
/// `propagate_first`: propagate at the first iteration of the initialisation.
pub struct StageInputs<'a> {
    pub ref_feat: &'a GpuTensor,
    pub src_feats: &'a [&'a GpuTensor],
    pub uni: &'a StageUniforms,
    pub prev: Option<(&'a GpuTensor, &'a GpuTensor)>,
    pub propagate_first: bool,
}

/// What a stage's iterations share: the offsets and the feature weights.
struct Setup {
    /// The stage's `PmParams` uniform.
    params: Arc<GpuBuffer>,
    prop_offsets: Option<GpuTensor>,
    eval_offsets: GpuTensor,
    fw: GpuTensor,
}

/// Which iteration: the initialisation (no depth yet), the last of stage 1.
#[derive(Clone, Copy)]
struct Iteration {
    init: bool,
    last_of_stage1: bool,
}

/// The tensors an iteration scores: hypotheses, aggregated correlations, view weights.
#[derive(Clone, Copy)]
struct Scored<'a> {
    hyp: &'a GpuTensor,
    agg: &'a GpuTensor,
    vw: &'a GpuTensor,
}

/// The warp of source view `v`.
fn warp_view<'a>(inp: &'a StageInputs, v: usize, src: &'a GpuTensor, hyp: &'a GpuTensor) -> ops::GpuWarpView<'a> {
    WarpView {
        warp: &inp.uni.warps[v],
        ref_feat: inp.ref_feat,
        src_feat: src,
        hyp,
        src_size: (src.shape[0], src.shape[1]),
    }
}
