//! Learned PatchMatch, stages 3 -> 2 -> 1 (SPEC 3): hypotheses, adaptive
//! propagation, adaptive evaluation with fused warping, regression.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec};
use crate::model::weights::Weights;
use crate::nn::conv::View;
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
    StageConfig { stage: 1, channels: 16, groups: 4, iterations: 1, samples: 8, interval_scale: 0.005, range: 6, prop_neighbors: 0 },
    StageConfig { stage: 2, channels: 32, groups: 8, iterations: 2, samples: 8, interval_scale: 0.0125, range: 4, prop_neighbors: 8 },
    StageConfig { stage: 3, channels: 64, groups: 8, iterations: 2, samples: 16, interval_scale: 0.025, range: 2, prop_neighbors: 16 },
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
        let dilated = ConvKind::Conv { k: 3, stride: 1, pad: d, dil: d };
        let propa_conv = if cfg.prop_neighbors > 0 {
            Some(w.conv(&format!("{p}.propa_conv"), c, 2 * cfg.prop_neighbors, dilated, true)?.to_gpu(gpu))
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
        Ok(PatchMatchStage { cfg, propa_conv, eval_conv, feature_weight_mlp, similarity_mlp, pixel_wise_mlp })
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
        let hw = h * w;
        let nviews = src_feats.len();
        let (c, g) = (cfg.channels, cfg.groups);
        let ed = cfg.range - 1;

        // Set-up: offsets and feature weights, shared by all iterations.
        let prop_offsets = self.propa_conv.as_ref().map(|conv| {
            let t = gpu.tensor(&[2 * cfg.prop_neighbors, h, w]);
            conv.record(list, View::hwc(ref_feat), h, w, View::chw(&t));
            t
        });
        let eval_offsets = gpu.tensor(&[18, h, w]);
        self.eval_conv.record(list, View::hwc(ref_feat), h, w, View::chw(&eval_offsets));
        let fw = gpu.tensor(&[9, h, w]);
        list.push(
            "feature_weights",
            KernelSpec::new("pm_feature_weights").u("H", h).u("W", w).u("C", c).u("G", g).u("ED", ed),
            vec![(&ref_feat.buffer).into(), (&eval_offsets.buffer).into(), (&self.feature_weight_mlp).into(), (&fw.buffer).into()],
            hw,
            (hw * 9 * (c + 16 * g + 128 + 8)) as u64,
        );

        let mut depth: Option<GpuTensor> = prev.map(|(d, _)| d.clone());
        let mut view_weights: Option<GpuTensor> = prev.map(|(_, v)| v.clone());
        let mut depths = Vec::new();
        let mut prob = None;
        for iter in 0..cfg.iterations {
            let init = depth.is_none();
            let ns = if init { INIT_SAMPLES } else { cfg.samples };
            let last_of_stage1 = cfg.stage == 1 && iter + 1 == cfg.iterations;
            let p = if (init && !propagate_first) || last_of_stage1 { 0 } else { cfg.prop_neighbors };
            let nh = ns + p;

            // (a, b) hypotheses with propagation.
            let hyp = gpu.tensor(&[nh, h, w]);
            let dummy = &eval_offsets; // bound where a kernel instance reads nothing
            list.push(
                "hypotheses",
                KernelSpec::new("pm_hypotheses").u("H", h).u("W", w).u("NS", ns).b("INIT", init).u("P", p).u("PD", cfg.range).u("NH", nh),
                vec![
                    (&uni.params).into(),
                    (&depth.as_ref().unwrap_or(dummy).buffer).into(),
                    (&prop_offsets.as_ref().filter(|_| p > 0).unwrap_or(dummy).buffer).into(),
                    (&hyp.buffer).into(),
                ],
                hw,
                0,
            );

            // (d3) pixel-wise view weights, once, at the first iteration of stage 3.
            if view_weights.is_none() {
                let vw = gpu.tensor(&[nviews, h, w]);
                let mlp = self.pixel_wise_mlp.as_ref().expect("view weights are computed at stage 3");
                for (v, src) in src_feats.iter().enumerate() {
                    list.push(
                        "view_weights",
                        KernelSpec::new("pm_view_weight").u("H", h).u("W", w).u("C", c).u("G", g).u("NH", nh),
                        vec![
                            (&uni.warps[v]).into(),
                            (&ref_feat.buffer).into(),
                            (&src.buffer).into(),
                            (&hyp.buffer).into(),
                            mlp.into(),
                            (&vw.buffer).into(),
                        ],
                        hw,
                        (hw * nh * (4 * c + c + 16 * g + 136)) as u64,
                    );
                }
                view_weights = Some(vw);
            }
            let vw = view_weights.as_ref().unwrap();

            // (d1, d2, d4) fused warping + correlation + weighted accumulation.
            let agg = gpu.tensor(&[g, nh, h, w]);
            for (v, src) in src_feats.iter().enumerate() {
                list.push(
                    "warp_accumulate",
                    KernelSpec::new("pm_warp_accumulate").u("H", h).u("W", w).u("C", c).u("G", g).u("NH", nh),
                    vec![
                        (&uni.warps[v]).into(),
                        (&ref_feat.buffer).into(),
                        (&src.buffer).into(),
                        (&hyp.buffer).into(),
                        (&vw.buffer).into(),
                        (&agg.buffer).into(),
                    ],
                    hw * nh,
                    (hw * nh * 5 * c) as u64,
                );
            }
            // (d5) similarity MLP.
            let cost = gpu.tensor(&[nh, h, w]);
            list.push(
                "similarity",
                KernelSpec::new("pm_similarity").u("H", h).u("W", w).u("G", g).u("NH", nh).u("V", nviews),
                vec![(&agg.buffer).into(), (&vw.buffer).into(), (&self.similarity_mlp).into(), (&cost.buffer).into()],
                hw * nh,
                (hw * nh * (16 * g + 136)) as u64,
            );
            // (c, d6-d8) depth weights, spatial aggregation, softmax, regression.
            let pr = gpu.tensor(&[nh, h, w]);
            let d = gpu.tensor(&[h, w]);
            list.push(
                "score",
                KernelSpec::new("pm_score")
                    .u("H", h)
                    .u("W", w)
                    .u("NH", nh)
                    .u("ED", ed)
                    .f("SIGMA", cfg.interval_scale)
                    .b("INVERSE", last_of_stage1),
                vec![
                    (&uni.params).into(),
                    (&hyp.buffer).into(),
                    (&cost.buffer).into(),
                    (&fw.buffer).into(),
                    (&eval_offsets.buffer).into(),
                    (&pr.buffer).into(),
                    (&d.buffer).into(),
                ],
                hw,
                (hw * nh * 9 * 10) as u64,
            );
            depths.push(d.clone());
            depth = Some(d);
            prob = Some(pr);
        }
        StageOutputs { depths, prob: prob.unwrap(), view_weights: view_weights.unwrap() }
    }
}

/// Bytes of a `PmParams` uniform (SPEC 3.3): depth range, perturbation step, jitter, seed.
pub fn params_bytes(depth_min: f32, depth_max: f32, interval_scale: f32, jitter: Jitter) -> Vec<u8> {
    let inv_max = 1.0 / depth_max;
    let inv_min = 1.0 / depth_min;
    let step = (inv_min - inv_max) * interval_scale;
    let (fixed, seed) = match jitter {
        Jitter::Fixed(u) => (u, 0u32),
        Jitter::Seeded(s) => (-1.0, s),
    };
    let mut v: Vec<u8> = Vec::with_capacity(48);
    for f in [inv_max, inv_min, depth_min, depth_max, step, fixed, 0.0, 0.0] {
        v.extend_from_slice(&f.to_le_bytes());
    }
    for u in [seed, 0, 0, 0] {
        v.extend_from_slice(&u.to_le_bytes());
    }
    v
}

/// Bytes of a warp block: `[R | t]` rows, then (view index, first-view flag).
pub fn warp_bytes(rows: &[[f32; 4]; 3], view: u32, first: bool) -> Vec<u8> {
    let mut v: Vec<u8> = Vec::with_capacity(64);
    for r in rows {
        for f in r {
            v.extend_from_slice(&f.to_le_bytes());
        }
    }
    for u in [view, first as u32, 0, 0] {
        v.extend_from_slice(&u.to_le_bytes());
    }
    v
}
