//! The backbone's part of one end-to-end training step on the device (issue 19):
//! FeatureNet's train-mode forward once per view, the three PatchMatch stages in
//! train mode, their five depth terms (SPEC 7.1, `pm_loss`) and the backward of
//! both, back to FeatureNet's parameters. The original hands the head a detached
//! stage-1 depth, so the head's loss never reaches the backbone: the head's step
//! (`train::head`) runs beside this one on the same images.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::nn::featurenet_train::{
    FeatBackward, FeatForward, FeatGrads, FeatParams, FeatTape, learnable, record_featurenet_backward, record_featurenet_forward,
};
use crate::nn::fmap::Fmap;
use crate::nn::reduce::ReduceRows;
use crate::train::loss::LossConfig;
use crate::train::pm_loss::{StageDepth, record_pm_depth_loss};
use crate::train::stage_train::StageBatch;
use crate::train::stage_train_gpu::{GpuStageParams, GpuStageTape, crop, record_patchmatch_forward};
use crate::train::stage_train_gpu_bwd::{GpuStageBackward, record_patchmatch_backward};

/// What the backbone's step reads besides its parameters.
pub struct BackboneInputs<'a> {
    /// Every view's image `[B, 3, H, W]` (0 = the reference).
    pub images: &'a [Fmap],
    /// `proj[s - 1]`: projection matrices `[B, V, 4, 4]` at stage `s`.
    pub proj: [&'a [f32]; 3],
    pub depth_min: &'a [f32],
    pub depth_max: &'a [f32],
    /// The stratified initialisation's fixed draw.
    pub jitter: f32,
    /// `truth[s - 1]`: stage `s`'s ground-truth depth and valid mask, `[B, 1, H/2^s, W/2^s]`.
    pub truth: [(&'a Fmap, &'a Fmap); 3],
    /// Whether the forward updates the BatchNorm running statistics (in the
    /// parameter buffers), once per call as the original's train mode.
    pub update_running: bool,
    /// How far back the backward runs; the parts it does not reach keep their
    /// running statistics (a frozen part is frozen whole).
    pub reach: Reach,
}

/// How far back a backbone step's backward runs (what `train --full --freeze` leaves learning).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reach {
    /// Through the stages back to FeatureNet's parameters.
    FeatureNet,
    /// The stages' parameters only (FeatureNet's backward is not recorded).
    Stages,
    /// No backward: the forward and its depth terms only.
    Nothing,
}

/// One recorded backbone step: gradients, the five depth terms and the forward's tapes.
pub struct BackboneStep {
    /// FeatureNet's gradients summed over its view calls, packed in [`learnable`]'s
    /// order (`None` unless the backward reaches FeatureNet).
    pub featurenet: Option<Arc<GpuBuffer>>,
    /// The stages' gradients, stage 3 first (empty with [`Reach::Nothing`]).
    pub stages: Vec<GpuStageBackward>,
    /// The five PatchMatch depth terms in the forward's order (stage 3's iterations first).
    pub terms: Arc<GpuBuffer>,
    /// The forward's tapes (each iteration's depth per item), stage 3 first.
    pub tapes: Vec<GpuStageTape>,
}

impl BackboneStep {
    /// FeatureNet's gradients, read back, in [`learnable`]'s order.
    pub fn featurenet_grads(&self, gpu: &Gpu) -> Result<Vec<f32>> {
        let buf = self
            .featurenet
            .as_ref()
            .ok_or_else(|| Error::Invalid("backbone step: recorded without FeatureNet's backward (Reach::FeatureNet gives it)".into()))?;
        gpu.read_range(buf, 0, learnable_len())
    }
}

fn learnable_len() -> usize {
    learnable().iter().map(|t| t.len).sum()
}

/// A `[B, 1, h, w]` map over a dense tensor holding `B` planes.
fn plane_map(t: &GpuTensor, b: usize, (h, w): (usize, usize)) -> Fmap {
    Fmap {
        buf: t.buffer.clone(),
        offset: 0,
        bstride: h * w,
        b,
        c: 1,
        h,
        w,
    }
}

/// A `[B, C, H, W]` tensor as a dense map.
fn map_of(t: &GpuTensor) -> Fmap {
    let &[b, c, h, w] = &t.shape[..] else {
        panic!("stage_train_gpu_bwd gives [B, C, H, W] feature gradients")
    };
    Fmap {
        buf: t.buffer.clone(),
        offset: 0,
        bstride: c * h * w,
        b,
        c,
        h,
        w,
    }
}

fn check(inp: &BackboneInputs) -> Result<()> {
    let Some(first) = inp.images.first() else {
        return Err(Error::Invalid("backbone step: no images".into()));
    };
    let (b, h, w) = (first.b, first.h, first.w);
    if let Some((v, im)) = inp
        .images
        .iter()
        .enumerate()
        .find(|(_, im)| (im.b, im.c, im.h, im.w) != (b, 3, h, w))
    {
        return Err(Error::Invalid(format!(
            "backbone step: view {v}'s image is [{}, {}, {}, {}], view 0's [{b}, 3, {h}, {w}]",
            im.b, im.c, im.h, im.w
        )));
    }
    for (s, (gt, mask)) in (1..=3).zip(inp.truth) {
        let want = (b, 1, h >> s, w >> s);
        for (name, m) in [("depth_gt", gt), ("mask", mask)] {
            if (m.b, m.c, m.h, m.w) != want {
                return Err(Error::Invalid(format!(
                    "backbone step: stage {s}'s {name} is [{}, {}, {}, {}], the images need {want:?}",
                    m.b, m.c, m.h, m.w
                )));
            }
        }
    }
    Ok(())
}

/// Records the depth terms of every iteration and their gradients, per item `[H, W]`.
fn record_depth_terms(
    gpu: &Gpu,
    list: &mut CommandList,
    cfg: &LossConfig,
    inp: &BackboneInputs,
    tapes: &[GpuStageTape],
) -> Result<(Arc<GpuBuffer>, Vec<Vec<GpuTensor>>)> {
    let b = inp.images[0].b;
    let (mut maps, mut grads) = (vec![], vec![]);
    for st in tapes {
        let hw = st.h * st.w;
        for it in &st.iters {
            let depth = gpu.tensor(&[b, st.h, st.w]);
            for (i, d) in it.depth.iter().enumerate() {
                ReduceRows {
                    out_off: i * hw,
                    ..ReduceRows::add(&d.buffer, hw, &depth.buffer, false)
                }
                .record(gpu, list, "backbone step");
            }
            let ddepth = gpu.tensor(&[b, st.h, st.w]);
            maps.push((st.stage, plane_map(&depth, b, (st.h, st.w)), plane_map(&ddepth, b, (st.h, st.w))));
            grads.push((ddepth, st.h, st.w));
        }
    }
    let outputs: Vec<StageDepth> = maps
        .iter()
        .map(|(s, depth, ddepth)| StageDepth {
            depth,
            gt: inp.truth[s - 1].0,
            mask: inp.truth[s - 1].1,
            ddepth,
        })
        .collect();
    let terms = gpu.buffer(4 * outputs.len() as u64);
    record_pm_depth_loss(gpu, list, cfg, &outputs, &terms)?;
    let items = grads
        .iter()
        .map(|(dd, h, w)| (0..b).map(|i| crop(gpu, list, &dd.buffer, i * h * w, (1, *h, *w))).collect())
        .collect();
    Ok((terms, items))
}

/// FeatureNet's backward of every view call from its features' gradients,
/// summed in view order into one packed buffer.
fn record_featurenet_grads(
    gpu: &Gpu,
    list: &mut CommandList,
    params: &FeatParams,
    ftapes: &[FeatTape],
    stages: &[GpuStageBackward],
) -> Result<Arc<GpuBuffer>> {
    let n = learnable_len();
    let total = gpu.buffer(4 * n as u64);
    for (v, tape) in ftapes.iter().enumerate() {
        // stages come stage 3 first; FeatureNet's outputs stage 1 first
        let dout: [Fmap; 3] = std::array::from_fn(|k| map_of(&stages[2 - k].dfeat[v]));
        let scratch = (v > 0).then(|| gpu.buffer(4 * n as u64));
        let grads = FeatGrads::packed(scratch.as_ref().unwrap_or(&total), 0);
        let a = FeatBackward {
            tape,
            dout: [&dout[0], &dout[1], &dout[2]],
            params,
            grads: &grads,
        };
        record_featurenet_backward(gpu, list, &a)?;
        if let Some(s) = &scratch {
            ReduceRows::add(s, n, &total, true).record(gpu, list, "backbone step");
        }
    }
    Ok(total)
}

/// Records the backbone's forward, depth terms and backward (as far as `inp.reach`) for one batch.
/// `stages` as `upload_stage_params` gives them; `feat` FeatureNet's parameters.
pub fn record_backbone_step(
    gpu: &Gpu,
    list: &mut CommandList,
    (feat, stages): (&FeatParams, &[GpuStageParams]),
    inp: &BackboneInputs,
    cfg: &LossConfig,
) -> Result<BackboneStep> {
    check(inp)?;
    let ftapes = inp
        .images
        .iter()
        .map(|image| {
            let a = FeatForward {
                image,
                params: feat,
                update_running: inp.update_running && inp.reach == Reach::FeatureNet,
            };
            record_featurenet_forward(gpu, list, &a)
        })
        .collect::<Result<Vec<_>>>()?;
    let feats: Vec<[Fmap; 3]> = ftapes.iter().map(|t| t.out.clone()).collect();
    let im = &inp.images[0];
    let batch = StageBatch {
        b: im.b,
        views: inp.images.len(),
        features: &feats,
        proj: inp.proj,
        depth_min: inp.depth_min,
        depth_max: inp.depth_max,
        jitter: inp.jitter,
        size1: (im.h / 2, im.w / 2),
    };
    let tapes = record_patchmatch_forward(gpu, list, stages, &batch, inp.update_running && inp.reach != Reach::Nothing)?;
    let (terms, ddepth) = record_depth_terms(gpu, list, cfg, inp, &tapes)?;
    let stage_grads = match inp.reach {
        Reach::Nothing => Vec::new(),
        _ => record_patchmatch_backward(gpu, list, stages, &batch, &tapes, &ddepth)?,
    };
    let featurenet = match inp.reach {
        Reach::FeatureNet => Some(record_featurenet_grads(gpu, list, feat, &ftapes, &stage_grads)?),
        _ => None,
    };
    Ok(BackboneStep {
        featurenet,
        stages: stage_grads,
        terms,
        tapes,
    })
}
