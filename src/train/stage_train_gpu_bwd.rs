//! The backward of the three PatchMatch stages on the device (issue 19 item 1):
//! [`crate::train::stage_train_bwd`]'s graph recorded from the forward's tapes
//! ([`crate::train::stage_train_gpu`]) with the training kernels of
//! `nn::patchmatch_train` and `nn::mlp_train`, the same detach points and the
//! same order of every sum: per iteration regression → spatial aggregation →
//! similarity MLP → correlation → warp, then per stage the feature-weight net,
//! its sampling and both offset convolutions. Gradients that several calls
//! contribute to are summed by [`ReduceRows`] (fixed order, no atomics).

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::model::patchmatch::StageConfig;
use crate::nn::conv_dilated::{DilatedConv, DilatedWeights};
use crate::nn::fmap::{Fmap, ParamSlice};
use crate::nn::mlp_train::{MlpBackward, MlpGrads, MlpKind, MlpParams, MlpTape, record_mlp_backward, volume_map};
use crate::nn::patchmatch_train::{
    AggShape, AggregateBwd, CorrShape, CorrelationBwd, FeatureWeightsBwd, FwShape, PropShape, PropagationBwd, RegressBwd, RegressShape,
    ViewCorrBwd, ViewWeightBwd, WarpBwd, WarpShape, record_aggregate_bwd, record_correlation_bwd, record_feature_weights_bwd,
    record_propagation_bwd, record_regress_bwd, record_view_corr_bwd, record_view_weight_bwd, record_warp_bwd,
};
use crate::nn::reduce::{ReduceRows, record_fill};
use crate::train::stage_train::{StageBatch, block, offset_geom, stage_params, warp_rows};
use crate::train::stage_train_gpu::{Ctx, GpuIterTape, GpuStageParams, GpuStageTape, crop, stage_tensors};

const LABEL: &str = "stage_train_bwd";

/// One stage's parameter gradients on the device: one buffer holding the
/// tensors in [`crate::train::stage_train::StageParams::named`]'s order
/// (`names`: name, offset, length), the slices the kernels write.
pub struct GpuStageGrads {
    pub cfg: StageConfig,
    pub buf: Arc<GpuBuffer>,
    pub names: Vec<(String, usize, usize)>,
    pub propa: Option<(ParamSlice, ParamSlice)>,
    pub eval: (ParamSlice, ParamSlice),
    pub feature_weight: MlpGrads,
    pub similarity: MlpGrads,
    pub pixel_wise: Option<MlpGrads>,
}

impl GpuStageGrads {
    /// A fresh gradient buffer for stage `cfg` (written by [`record_stage_backward`]).
    pub fn new(gpu: &Gpu, cfg: StageConfig) -> Self {
        let (s, mut at) = (cfg.stage, 0);
        let names: Vec<(String, usize, usize)> = stage_tensors(&cfg, true)
            .into_iter()
            .map(|(name, len)| {
                at += len;
                (name, at - len, len)
            })
            .collect();
        let buf = gpu.buffer(at.max(1) as u64 * 4);
        let slice = |name: &str| {
            let (_, off, len) = names.iter().find(|(n, ..)| n == name).expect("laid out above");
            ParamSlice::new(buf.clone(), *off, *len)
        };
        let conv = |c: &str| {
            (
                slice(&format!("patchmatch_{s}.{c}.weight")),
                slice(&format!("patchmatch_{s}.{c}.bias")),
            )
        };
        let mlp = |kind| {
            let b = block(kind, &cfg);
            MlpGrads::new(&b, |name, _| slice(&format!("{}.{name}", b.prefix(s))))
        };
        GpuStageGrads {
            cfg,
            propa: (cfg.prop_neighbors > 0).then(|| conv("propa_conv")),
            eval: conv("eval_conv"),
            feature_weight: mlp(MlpKind::FeatureWeight),
            similarity: mlp(MlpKind::Similarity),
            pixel_wise: (s == 3).then(|| mlp(MlpKind::PixelWise)),
            buf: buf.clone(),
            names,
        }
    }

    /// Where block `kind`'s gradients lie in [`Self::buf`]: (offset, length).
    fn block_range(&self, kind: MlpKind) -> (usize, usize) {
        let prefix = block(kind, &self.cfg).prefix(self.cfg.stage);
        let mine: Vec<_> = self.names.iter().filter(|(n, ..)| n.starts_with(&prefix)).collect();
        (mine[0].1, mine.iter().map(|(_, _, l)| l).sum())
    }

    /// Every gradient, named as the state dict's, read back.
    pub fn read(&self, gpu: &Gpu) -> Result<Vec<(String, Vec<f32>)>> {
        let all = gpu.read_range(&self.buf, 0, self.names.iter().map(|(_, _, l)| l).sum())?;
        Ok(self.names.iter().map(|(n, o, l)| (n.clone(), all[*o..o + l].to_vec())).collect())
    }
}

/// `dst[off..] (+)= src` (added when `accumulate`), in one fixed-order pass.
fn add_at(gpu: &Gpu, list: &mut CommandList, src: &GpuTensor, dst: &GpuTensor, off: usize, accumulate: bool) {
    ReduceRows {
        out_off: off,
        ..ReduceRows::add(&src.buffer, src.len(), &dst.buffer, accumulate)
    }
    .record(gpu, list, LABEL);
}

/// A zeroed tensor.
fn zeros(gpu: &Gpu, list: &mut CommandList, shape: &[usize]) -> GpuTensor {
    let t = gpu.tensor(shape);
    record_fill(gpu, list, LABEL, &t.buffer, 0, t.len(), 0.0);
    t
}

/// The sums a stage's backward builds up (all zero at the start).
struct Acc {
    /// `[B, 18, H, W]`, `[B, 2P, H, W]`, `[B, 9, H, W]`.
    deval: GpuTensor,
    dprop: GpuTensor,
    dfw: GpuTensor,
    /// The reference features' gradient `[B, C, H, W]`.
    dfr: GpuTensor,
    /// `dsrc[v][b]`: source view `v + 1`'s features' gradient `[C, H, W]` of item `b`.
    dsrc: Vec<Vec<GpuTensor>>,
}

/// The backward's view of one stage: the forward's context, tape and gradients.
struct Back<'a> {
    ctx: Ctx<'a>,
    st: &'a GpuStageTape,
    grads: &'a GpuStageGrads,
}

impl Back<'_> {
    fn gpu(&self) -> &Gpu {
        self.ctx.gpu
    }

    fn cfg(&self) -> StageConfig {
        self.ctx.p.cfg
    }

    fn agg_shape(&self, nh: usize, b: usize) -> AggShape {
        AggShape {
            w: self.ctx.w,
            h: self.ctx.h,
            nh,
            ed: self.cfg().range - 1,
            inv_dmax: 1.0 / self.ctx.inp.depth_max[b],
            inv_dmin: 1.0 / self.ctx.inp.depth_min[b],
            sigma: self.cfg().interval_scale,
        }
    }

    /// `c` planes of item `b` of a batch buffer holding `c` planes per item.
    fn item(&self, list: &mut CommandList, buf: &Arc<GpuBuffer>, off: usize, c: usize, b: usize) -> GpuTensor {
        crop(self.gpu(), list, buf, off + b * c * self.ctx.hw(), (c, self.ctx.h, self.ctx.w))
    }

    fn acc(&self, list: &mut CommandList) -> Acc {
        let (gpu, cfg, b, (h, w)) = (self.gpu(), self.cfg(), self.ctx.b, (self.ctx.h, self.ctx.w));
        let mut z = |c: usize| zeros(gpu, list, &[b, c, h, w]);
        let (deval, dprop, dfw, dfr) = (z(18), z(2 * cfg.prop_neighbors.max(1)), z(9), z(cfg.channels));
        let dsrc = (0..self.ctx.nv)
            .map(|_| (0..b).map(|_| zeros(gpu, list, &[cfg.channels, h, w])).collect())
            .collect();
        Acc {
            deval,
            dprop,
            dfw,
            dfr,
            dsrc,
        }
    }

    /// A block's backward into its gradients: written at the first call,
    /// added (through a scratch copy) at the later ones.
    fn mlp_bwd(
        &self,
        list: &mut CommandList,
        (kind, tape, params): (MlpKind, &MlpTape, &MlpParams),
        dout: &Fmap,
        dx: &Fmap,
        first: bool,
    ) -> Result<()> {
        let gpu = self.gpu();
        let (off, len) = self.grads.block_range(kind);
        let blk = block(kind, &self.cfg());
        let scratch = (!first).then(|| gpu.tensor(&[len]));
        let scratch_grads = scratch.as_ref().map(|t| MlpGrads::packed(&blk, &t.buffer, 0));
        let target = match (kind, &scratch_grads) {
            (_, Some(g)) => g,
            (MlpKind::Similarity, None) => &self.grads.similarity,
            (MlpKind::FeatureWeight, None) => &self.grads.feature_weight,
            (MlpKind::PixelWise, None) => self.grads.pixel_wise.as_ref().expect("stage 3"),
        };
        let a = MlpBackward {
            tape,
            dout,
            params,
            grads: target,
            dx: Some(dx),
            accumulate: false,
        };
        record_mlp_backward(gpu, list, &a)?;
        if let Some(t) = scratch {
            let dst = GpuTensor {
                buffer: self.grads.buf.clone(),
                shape: vec![len],
            };
            add_at(gpu, list, &t, &dst, off, true);
        }
        Ok(())
    }
}

impl Back<'_> {
    /// Regression, spatial aggregation and propagation of every item: the
    /// cost's gradient `[B, NH, HW]`; feature weights', offsets' gradients added to `acc`.
    fn score_bwd(&self, list: &mut CommandList, it: &GpuIterTape, ddepth: &[GpuTensor], inverse: bool, acc: &Acc) -> Result<GpuTensor> {
        let (gpu, cfg, nh, hw) = (self.gpu(), self.cfg(), it.nh, self.ctx.hw());
        let plane = |c: usize| gpu.tensor(&[c, self.ctx.h, self.ctx.w]);
        let dcost = gpu.tensor(&[self.ctx.b, nh, self.ctx.h, self.ctx.w]);
        for (b, dd) in ddepth.iter().enumerate() {
            let (dscore, dhyp) = (plane(nh), plane(nh));
            let r = RegressBwd {
                prob: &it.prob[b],
                hyp: &it.hyp[b],
                ddepth: dd,
                dscore: &dscore,
                dhyp: &dhyp,
                shape: RegressShape { b: 1, nh, hw },
                inverse,
            };
            record_regress_bwd(gpu, list, &r)?;
            let cost = self.item(list, &it.similarity.out.buf, it.similarity.out.offset, nh, b);
            let eval = self.item(list, &self.st.eval_offsets.buffer, 0, 18, b);
            let (dc, dfw, doff) = (plane(nh), plane(9), plane(18));
            let a = AggregateBwd {
                hyp: &it.hyp[b],
                cost: &cost,
                fw: &self.st.fw[b],
                offsets: &eval,
                dscore: &dscore,
                dcost: &dc,
                dfw: &dfw,
                doffsets: &doff,
                shape: self.agg_shape(nh, b),
            };
            record_aggregate_bwd(gpu, list, &a)?;
            add_at(gpu, list, &dfw, &acc.dfw, b * 9 * hw, true);
            add_at(gpu, list, &doff, &acc.deval, b * 18 * hw, true);
            add_at(gpu, list, &dc, &dcost, b * nh * hw, false);
            let propagated = it.pre[b].len() < it.hyp[b].len();
            if let Some(off) = self.st.prop_offsets.as_ref().filter(|_| propagated) {
                let np = cfg.prop_neighbors;
                let offsets = self.item(list, &off.buffer, 0, 2 * np, b);
                let dpo = plane(2 * np);
                let p = PropagationBwd {
                    pre: &it.pre[b],
                    offsets: &offsets,
                    dhyp: &dhyp,
                    doffsets: &dpo,
                    shape: PropShape {
                        w: self.ctx.w,
                        h: self.ctx.h,
                        ns: nh - np,
                        np,
                        pd: cfg.range,
                    },
                };
                record_propagation_bwd(gpu, list, &p)?;
                add_at(gpu, list, &dpo, &acc.dprop, b * 2 * np * hw, true);
            }
        }
        Ok(dcost)
    }

    /// Similarity MLP, view aggregation / correlation, (at stage 3's first
    /// iteration the view weights' path) and warp of iteration `t`.
    fn corr_bwd(&self, list: &mut CommandList, it: &GpuIterTape, dcost: &GpuTensor, t: usize, acc: &Acc) -> Result<()> {
        let (gpu, cfg, nh) = (self.gpu(), self.cfg(), it.nh);
        let (b_n, g, c, (h, w)) = (self.ctx.b, cfg.groups, cfg.channels, (self.ctx.h, self.ctx.w));
        let dagg = gpu.tensor(&[b_n * g * nh * self.ctx.hw()]);
        let dout = volume_map(&dcost.buffer, 0, [b_n, 1, nh, h, w]);
        let dx = volume_map(&dagg.buffer, 0, [b_n, g, nh, h, w]);
        let sim = (MlpKind::Similarity, &it.similarity, &self.ctx.p.similarity);
        self.mlp_bwd(list, sim, &dout, &dx, t == 0)?;
        let want_vw = t == 0 && !self.st.pixel_wise.is_empty();
        let items = (0..b_n)
            .map(|b| self.item_corr_bwd(list, it, &dagg, b, want_vw))
            .collect::<Result<Vec<_>>>()?;
        if want_vw {
            self.view_weight_bwd(list, &items, nh)?;
        }
        for (b, x) in items.iter().enumerate() {
            add_at(gpu, list, &x.dfr, &acc.dfr, b * c * self.ctx.hw(), true);
            for (v, d) in x.dwf.iter().enumerate() {
                let a = WarpBwd {
                    rows: warp_rows(self.ctx.inp.proj[cfg.stage - 1], self.ctx.inp.views, b, v + 1)?,
                    hyp: &it.hyp[b],
                    dwf: d,
                    dsrc: &acc.dsrc[v][b],
                    shape: WarpShape { w, h, nh, c },
                    accumulate: true,
                };
                record_warp_bwd(gpu, list, &a)?;
            }
        }
        Ok(())
    }

    fn corr_shape(&self, nh: usize) -> CorrShape {
        let cfg = self.cfg();
        CorrShape {
            hw: self.ctx.hw(),
            nh,
            c: cfg.channels,
            g: cfg.groups,
            nv: self.ctx.nv,
        }
    }

    /// Item `b`'s view-aggregation backward: the recomputed warps and the
    /// gradients of the warped features, `Fr` and (when `want_vw`) the view weights.
    fn item_corr_bwd(&self, list: &mut CommandList, it: &GpuIterTape, dagg: &GpuTensor, b: usize, want_vw: bool) -> Result<ItemGrads> {
        let (gpu, shape) = (self.gpu(), self.corr_shape(it.nh));
        let (c, gn, (h, w)) = (shape.c, shape.g * shape.nh, (self.ctx.h, self.ctx.w));
        let wf = self.ctx.warped(list, &it.hyp[b], b)?;
        let (dagg_b, agg_b) = (self.item(list, &dagg.buffer, 0, gn, b), self.item(list, &it.agg.buffer, 0, gn, b));
        let fr = self.item(list, &self.ctx.fr.buffer, 0, c, b);
        let (dfr, dvw) = (gpu.tensor(&[c, h, w]), gpu.tensor(&[self.ctx.nv, h, w]));
        let dwf: Vec<GpuTensor> = wf.iter().map(|_| gpu.tensor(&[c, shape.nh, h, w])).collect();
        for (v, wf_v) in wf.iter().enumerate() {
            let a = CorrelationBwd {
                dagg: &dagg_b,
                agg: &agg_b,
                vw: &self.st.view_weights[b],
                wf: wf_v,
                fr: &fr,
                dwf: &dwf[v],
                dfr: &dfr,
                dvw: &dvw,
                shape,
                view: v,
                first: v == 0,
                want_vw,
            };
            record_correlation_bwd(gpu, list, &a)?;
        }
        Ok(ItemGrads { wf, fr, dwf, dfr, dvw })
    }

    /// Stage 3's first iteration: view weights → pixel-wise net (one call per
    /// source view over the batch) → per-view correlations, added to each item's
    /// `dwf[v]` and `dfr`.
    fn view_weight_bwd(&self, list: &mut CommandList, items: &[ItemGrads], nh: usize) -> Result<()> {
        let (gpu, shape) = (self.gpu(), self.corr_shape(nh));
        let (b_n, hw, (h, w)) = (self.ctx.b, shape.hw, (self.ctx.h, self.ctx.w));
        let net = self
            .ctx
            .p
            .pixel_wise
            .as_ref()
            .ok_or_else(|| Error::Invalid("stage_train_gpu_bwd: no pixel-wise net".into()))?;
        for (v, tape) in self.st.pixel_wise.iter().enumerate() {
            let dy = gpu.tensor(&[b_n, nh, h, w]);
            for (b, x) in items.iter().enumerate() {
                let y = self.item(list, &tape.out.buf, tape.out.offset, nh, b);
                let dvw = crop(gpu, list, &x.dvw.buffer, v * hw, (1, h, w));
                let dyb = gpu.tensor(&[nh, h, w]);
                record_view_weight_bwd(
                    gpu,
                    list,
                    &ViewWeightBwd {
                        y: &y,
                        dvw: &dvw,
                        dy: &dyb,
                        hw,
                        nh,
                    },
                )?;
                add_at(gpu, list, &dyb, &dy, b * nh * hw, false);
            }
            let dsim = gpu.tensor(&[b_n * shape.g * nh * hw]);
            let dout = volume_map(&dy.buffer, 0, [b_n, 1, nh, h, w]);
            let dx = volume_map(&dsim.buffer, 0, [b_n, shape.g, nh, h, w]);
            self.mlp_bwd(list, (MlpKind::PixelWise, tape, net), &dout, &dx, v == 0)?;
            for (b, x) in items.iter().enumerate() {
                let ds = self.item(list, &dsim.buffer, 0, shape.g * nh, b);
                let a = ViewCorrBwd {
                    dsim: &ds,
                    wf: &x.wf[v],
                    fr: &x.fr,
                    dwf: &x.dwf[v],
                    dfr: &x.dfr,
                    shape,
                };
                record_view_corr_bwd(gpu, list, &a)?;
            }
        }
        Ok(())
    }
}

/// One item's view-aggregation backward: the warps `wf[v]` and `Fr` it read,
/// the gradients of the warped features `dwf[v]`, of `Fr` and of the view weights `[V, H, W]`.
struct ItemGrads {
    wf: Vec<GpuTensor>,
    fr: GpuTensor,
    dwf: Vec<GpuTensor>,
    dfr: GpuTensor,
    dvw: GpuTensor,
}

impl Back<'_> {
    /// The feature-weight net, its (detached-`Fr`) sampling and both offset
    /// convolutions, after the iterations; the reference features' gradient added to `acc.dfr`.
    fn offsets_bwd(&self, list: &mut CommandList, acc: &Acc) -> Result<()> {
        let (gpu, cfg, p) = (self.gpu(), self.cfg(), self.ctx.p);
        let (b_n, g, hw, (h, w)) = (self.ctx.b, cfg.groups, self.ctx.hw(), (self.ctx.h, self.ctx.w));
        let dcorr = gpu.tensor(&[b_n * g * 9 * hw]);
        let dout = volume_map(&acc.dfw.buffer, 0, [b_n, 1, 9, h, w]);
        let dx = volume_map(&dcorr.buffer, 0, [b_n, g, 9, h, w]);
        let fwn = (MlpKind::FeatureWeight, &self.st.feature_weight, &p.feature_weight);
        self.mlp_bwd(list, fwn, &dout, &dx, true)?;
        let shape = FwShape {
            w,
            h,
            c: cfg.channels,
            g,
            ed: cfg.range - 1,
        };
        for b in 0..b_n {
            let fr = self.item(list, &self.ctx.fr.buffer, 0, cfg.channels, b);
            let eval = self.item(list, &self.st.eval_offsets.buffer, 0, 18, b);
            let dc = self.item(list, &dcorr.buffer, 0, g * 9, b);
            let doff = gpu.tensor(&[18, h, w]);
            let a = FeatureWeightsBwd {
                fr: &fr,
                offsets: &eval,
                dcorr: &dc,
                doffsets: &doff,
                shape,
                accumulate: false,
            };
            record_feature_weights_bwd(gpu, list, &a)?;
            add_at(gpu, list, &doff, &acc.deval, b * 18 * hw, true);
        }
        self.conv_bwd(list, (&p.eval, &self.grads.eval), &acc.deval, &acc.dfr)?;
        if let (Some(prm), Some(grads)) = (&p.propa, &self.grads.propa) {
            self.conv_bwd(list, (prm, grads), &acc.dprop, &acc.dfr)?;
        }
        Ok(())
    }

    /// One offset convolution's weight and bias gradients, its input gradient added to `dfr`.
    fn conv_bwd(
        &self,
        list: &mut CommandList,
        (prm, grads): (&(ParamSlice, ParamSlice), &(ParamSlice, ParamSlice)),
        dy: &GpuTensor,
        dfr: &GpuTensor,
    ) -> Result<()> {
        let conv = DilatedConv {
            geom: offset_geom(&self.cfg(), prm.1.len),
            b: self.ctx.b,
            h: self.ctx.h,
            w: self.ctx.w,
        };
        let dw = DilatedWeights {
            weight: &grads.0,
            bias: Some(&grads.1),
        };
        conv.record_backward_weight(self.gpu(), list, &dw, &self.ctx.fr, dy)?;
        conv.record_backward_data(self.gpu(), list, &prm.0, dy, dfr, true)
    }
}

/// One stage's gradients on the device.
pub struct GpuStageBackward {
    pub grads: GpuStageGrads,
    /// `dfeat[v]`: view `v`'s stage features' gradient `[B, C, H, W]` (0 = the reference).
    pub dfeat: Vec<GpuTensor>,
}

/// Records one stage's backward from its iterations' depth gradients
/// `ddepth[t][b]` `[H, W]` and the forward's tape `st`.
pub fn record_stage_backward(
    gpu: &Gpu,
    list: &mut CommandList,
    p: &GpuStageParams,
    inp: &StageBatch<Fmap>,
    st: &GpuStageTape,
    ddepth: &[Vec<GpuTensor>],
) -> Result<GpuStageBackward> {
    let cfg = p.cfg;
    let what = format!("stage_train_gpu_bwd: stage {}", cfg.stage);
    if ddepth.len() != st.iters.len() || ddepth.iter().any(|d| d.len() != inp.b) {
        return Err(Error::Invalid(format!(
            "{what}: {} iterations of {} items, depth gradients for {} iterations given",
            st.iters.len(),
            inp.b,
            ddepth.len()
        )));
    }
    let grads = GpuStageGrads::new(gpu, cfg);
    let back = Back {
        ctx: Ctx::new(gpu, p, inp)?,
        st,
        grads: &grads,
    };
    let acc = back.acc(list);
    for (t, (it, dd)) in st.iters.iter().zip(ddepth).enumerate() {
        if let Some(d) = dd.iter().find(|d| d.len() != back.ctx.hw()) {
            return Err(Error::Invalid(format!(
                "{what} iteration {t}: a depth gradient holds {} values, the stage's maps {}",
                d.len(),
                back.ctx.hw()
            )));
        }
        let inverse = cfg.stage == 1 && t + 1 == cfg.iterations;
        let dcost = back.score_bwd(list, it, dd, inverse, &acc)?;
        back.corr_bwd(list, it, &dcost, t, &acc)?;
    }
    back.offsets_bwd(list, &acc)?;
    let mut dfeat = vec![acc.dfr.clone()];
    let (c, hw) = (cfg.channels, back.ctx.hw());
    for items in &acc.dsrc {
        let d = gpu.tensor(&[inp.b, c, back.ctx.h, back.ctx.w]);
        items
            .iter()
            .enumerate()
            .for_each(|(b, t)| add_at(gpu, list, t, &d, b * c * hw, false));
        dfeat.push(d);
    }
    Ok(GpuStageBackward { grads, dfeat })
}

/// Records stages 3, 2, 1's backward from the depth gradients of every
/// iteration in the forward's order (stage 3's, then stage 2's, then stage 1's;
/// each `[b]` `[H, W]`) and the tapes of
/// [`crate::train::stage_train_gpu::record_patchmatch_forward`]; the stages'
/// gradients in the tapes' order (stage 3 first).
pub fn record_patchmatch_backward(
    gpu: &Gpu,
    list: &mut CommandList,
    params: &[GpuStageParams],
    inp: &StageBatch<Fmap>,
    tapes: &[GpuStageTape],
    ddepth: &[Vec<GpuTensor>],
) -> Result<Vec<GpuStageBackward>> {
    let want: usize = tapes.iter().map(|t| t.iters.len()).sum();
    if ddepth.len() != want {
        return Err(Error::Invalid(format!(
            "stage_train_gpu_bwd: {want} iterations in the tapes, {} depth gradients given",
            ddepth.len()
        )));
    }
    let mut at = 0;
    tapes
        .iter()
        .map(|st| {
            let p = stage_params(params, st.stage, |p| p.cfg.stage)?;
            let n = st.iters.len();
            at += n;
            record_stage_backward(gpu, list, p, inp, st, &ddepth[at - n..at])
        })
        .collect()
}
