//! The train-mode forward of the three PatchMatch stages on the device
//! (issue 19 item 2): the graph of [`crate::train::stage_train`] recorded
//! into one `CommandList` from the training kernels (`pm_warp_train`,
//! `pm_corr_train`, `pm_feature_corr`, `pm_view_weight_train`, the MLP blocks
//! of `mlp_train`, the dilated offset convolutions) and the inference ones
//! (`pm_hypotheses`, `pm_score`, nearest upsampling). Features are the
//! train-mode FeatureNet's planar `[B, C, H, W]` maps; the MLPs run once per
//! call over the batch (batch statistics), everything else per item.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::io::checkpoint::StateDict;
use crate::model::patchmatch::{INIT_SAMPLES, STAGES, StageConfig};
use crate::nn::Shaped;
use crate::nn::conv_dilated::{DilatedConv, DilatedWeights};
use crate::nn::fmap::{Fmap, ParamSlice};
use crate::nn::mlp_train::{MlpForward, MlpKind, MlpParams, MlpTape, record_mlp_forward, volume_map};
use crate::nn::patchmatch_ops::{
    EvalOffsets, HypothesisInputs, PmShape, Regression, ScoreInputs, ScoreOutputs, record_hypotheses, record_score,
};
use crate::nn::patchmatch_train::{
    At, CorrMode, CorrShape, CorrTrain, FeatureCorr, FwShape, WarpShape, WarpTrain, record_corr_train, record_feature_corr,
    record_view_weight_train, record_warp_train,
};
use crate::nn::rect::{PlaneSet, Rect, record_crop};
use crate::nn::resize::upsample_nearest_x2;
use crate::train::stage_train::{StageBatch, block, check_batch, offset_geom, pm_params, stage_params, tensor, warp_rows};

/// One stage's parameters on the device (slices of one buffer).
pub struct GpuStageParams {
    pub cfg: StageConfig,
    pub propa: Option<(ParamSlice, ParamSlice)>,
    pub eval: (ParamSlice, ParamSlice),
    pub feature_weight: MlpParams,
    pub similarity: MlpParams,
    pub pixel_wise: Option<MlpParams>,
}

/// Uploads every stage's tensors of a DDL-MVS state dict into one buffer;
/// index 0 = stage 1 (as [`STAGES`]). A missing or short tensor is an error naming it.
pub fn upload_stage_params(gpu: &Gpu, sd: &StateDict) -> Result<Vec<GpuStageParams>> {
    Ok(upload_stage_params_named(gpu, sd)?.0)
}

/// Where each stage tensor lies in the one parameter buffer: (name, offset, length).
pub type ParamLayout = Vec<(String, usize, usize)>;

/// [`upload_stage_params`], with the buffer and its layout (to read the running
/// statistics back after a train-mode forward).
pub fn upload_stage_params_named(gpu: &Gpu, sd: &StateDict) -> Result<(Vec<GpuStageParams>, Arc<GpuBuffer>, ParamLayout)> {
    let mut flat: Vec<f32> = Vec::new();
    let mut names: ParamLayout = Vec::new();
    let mut want = |name: String, len: usize| -> Result<()> {
        names.push((name.clone(), flat.len(), len));
        flat.extend(tensor::<f32>(sd, &name, len)?);
        Ok(())
    };
    for cfg in STAGES {
        for (name, len) in stage_tensors(&cfg, false) {
            want(name, len)?;
        }
    }
    let buf = gpu.upload(&[flat.len()], &flat).buffer;
    let slice = |name: &str| {
        let (_, off, len) = names.iter().find(|(n, ..)| n == name).expect("uploaded above");
        ParamSlice::new(buf.clone(), *off, *len)
    };
    Ok((stage_params_from(&slice), buf, names))
}

/// Stage `cfg`'s tensors (name, length) in [`crate::train::stage_train::StageParams::named`]'s
/// order: the offset convolutions, then the MLPs' tensors (with `learnable_only`
/// their learnable ones, else with the running statistics).
pub(crate) fn stage_tensors(cfg: &StageConfig, learnable_only: bool) -> Vec<(String, usize)> {
    let p = format!("patchmatch_{}", cfg.stage);
    let mut out = Vec::new();
    for (conv, n) in [("propa_conv", 2 * cfg.prop_neighbors), ("eval_conv", 18)] {
        if n > 0 {
            out.push((format!("{p}.{conv}.weight"), offset_geom(cfg, n).weight_len()));
            out.push((format!("{p}.{conv}.bias"), n));
        }
    }
    for kind in kinds(cfg) {
        let b = block(kind, cfg);
        let ts = if learnable_only { b.learnable() } else { b.tensors() };
        out.extend(ts.into_iter().map(|t| (format!("{}.{}", b.prefix(cfg.stage), t.name), t.len)));
    }
    out
}

fn kinds(cfg: &StageConfig) -> Vec<MlpKind> {
    let mut k = vec![MlpKind::FeatureWeight, MlpKind::Similarity];
    if cfg.stage == 3 {
        k.push(MlpKind::PixelWise);
    }
    k
}

/// Every stage's parameters from `slice(name)` (state-dict names, e.g. of a
/// whole network's flat layout); index 0 = stage 1.
pub fn stage_params_from(slice: &dyn Fn(&str) -> ParamSlice) -> Vec<GpuStageParams> {
    STAGES.iter().map(|&cfg| stage_slices(cfg, slice)).collect()
}

fn stage_slices(cfg: StageConfig, slice: &dyn Fn(&str) -> ParamSlice) -> GpuStageParams {
    let p = format!("patchmatch_{}", cfg.stage);
    let conv = |c: &str| (slice(&format!("{p}.{c}.weight")), slice(&format!("{p}.{c}.bias")));
    let mlp = |kind: MlpKind| {
        let b = block(kind, &cfg);
        MlpParams::new(&b, |name, _| slice(&format!("{}.{name}", b.prefix(cfg.stage))))
    };
    GpuStageParams {
        cfg,
        propa: (cfg.prop_neighbors > 0).then(|| conv("propa_conv")),
        eval: conv("eval_conv"),
        feature_weight: mlp(MlpKind::FeatureWeight),
        similarity: mlp(MlpKind::Similarity),
        pixel_wise: (cfg.stage == 3).then(|| mlp(MlpKind::PixelWise)),
    }
}

/// One iteration on the device; per-item tensors are indexed by item.
pub struct GpuIterTape {
    /// Hypotheses per pixel this iteration.
    pub nh: usize,
    /// Hypotheses before propagation `[NS, H, W]` and after `[NH, H, W]`.
    pub pre: Vec<GpuTensor>,
    pub hyp: Vec<GpuTensor>,
    /// `[B, G, NH, HW]`.
    pub agg: GpuTensor,
    /// The similarity net's forward (its output: the cost).
    pub similarity: MlpTape,
    /// The softmax over hypotheses `[NH, H, W]` and the regressed depth `[H, W]`, per item.
    pub prob: Vec<GpuTensor>,
    pub depth: Vec<GpuTensor>,
}

/// One stage on the device.
pub struct GpuStageTape {
    /// The stage (3, 2, 1) and its map size.
    pub stage: usize,
    pub h: usize,
    pub w: usize,
    /// The offset convolutions' outputs, `[B, 2P, H, W]` and `[B, 18, H, W]`.
    pub prop_offsets: Option<GpuTensor>,
    pub eval_offsets: GpuTensor,
    /// The feature-weight net's forward, once per stage.
    pub feature_weight: MlpTape,
    /// `[9, H, W]` per item.
    pub fw: Vec<GpuTensor>,
    pub pixel_wise: Vec<MlpTape>,
    /// `[V - 1, H, W]` per item.
    pub view_weights: Vec<GpuTensor>,
    pub iters: Vec<GpuIterTape>,
}

/// `c` planes of `h` x `w` of `buf` from element `off` on, as a fresh tensor.
pub(crate) fn crop(gpu: &Gpu, list: &mut CommandList, buf: &Arc<GpuBuffer>, off: usize, (c, h, w): (usize, usize, usize)) -> GpuTensor {
    let whole = GpuTensor {
        buffer: buf.clone(),
        shape: vec![(buf.size / 4) as usize],
    };
    let src = PlaneSet {
        tensor: &whole,
        offset: off,
        hw: (h, w),
    };
    record_crop(gpu, list, "stage_train_item", src, c, Rect::new(0, 0, h, w))
}

fn dense(f: &Fmap) -> Result<GpuTensor> {
    if f.offset != 0 || !f.is_dense() {
        return Err(Error::Invalid("stage_train_gpu: `features` must be dense maps at offset 0".into()));
    }
    Ok(GpuTensor {
        buffer: f.buf.clone(),
        shape: vec![f.b, f.c, f.h, f.w],
    })
}

/// What a stage's recording (forward or backward) reads.
pub(crate) struct Ctx<'a> {
    pub(crate) gpu: &'a Gpu,
    pub(crate) p: &'a GpuStageParams,
    pub(crate) inp: &'a StageBatch<'a, Fmap>,
    pub(crate) fr: GpuTensor,
    pub(crate) b: usize,
    pub(crate) nv: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    /// Whether the MLPs' calls update their BatchNorm running statistics (train mode's forward).
    pub(crate) update_running: bool,
}

impl<'a> Ctx<'a> {
    /// Stage `p.cfg.stage`'s context: its map size and reference features.
    pub(crate) fn new(gpu: &'a Gpu, p: &'a GpuStageParams, inp: &'a StageBatch<'a, Fmap>) -> Result<Self> {
        let scale = 1 << (p.cfg.stage - 1);
        Ok(Ctx {
            gpu,
            p,
            inp,
            fr: dense(&inp.features[0][p.cfg.stage - 1])?,
            b: inp.b,
            nv: inp.views - 1,
            h: inp.size1.0 / scale,
            w: inp.size1.1 / scale,
            update_running: false,
        })
    }
}

impl Ctx<'_> {
    pub(crate) fn hw(&self) -> usize {
        self.h * self.w
    }

    pub(crate) fn shape(&self) -> PmShape {
        PmShape {
            h: self.h,
            w: self.w,
            c: self.p.cfg.channels,
            g: self.p.cfg.groups,
        }
    }

    fn offsets(&self, list: &mut CommandList, (wt, bias): &(ParamSlice, ParamSlice)) -> Result<GpuTensor> {
        let conv = DilatedConv {
            geom: offset_geom(&self.p.cfg, bias.len),
            b: self.b,
            h: self.h,
            w: self.w,
        };
        let y = self.gpu.tensor(&[self.b, bias.len, self.h, self.w]);
        let wts = DilatedWeights {
            weight: wt,
            bias: Some(bias),
        };
        conv.record_forward(self.gpu, list, &wts, &self.fr, &y)?;
        Ok(y)
    }

    /// The feature-weight net over the batch; the weights per item.
    fn feature_weights(&self, list: &mut CommandList, eval: &GpuTensor) -> Result<(MlpTape, Vec<GpuTensor>)> {
        let (cfg, hw) = (self.p.cfg, self.hw());
        let corr = self.gpu.tensor(&[self.b * cfg.groups * 9 * hw]);
        for b in 0..self.b {
            let a = FeatureCorr {
                fr: At {
                    buf: &self.fr.buffer,
                    off: b * cfg.channels * hw,
                },
                offsets: At {
                    buf: &eval.buffer,
                    off: b * 18 * hw,
                },
                corr: At {
                    buf: &corr.buffer,
                    off: b * cfg.groups * 9 * hw,
                },
                shape: FwShape {
                    w: self.w,
                    h: self.h,
                    c: cfg.channels,
                    g: cfg.groups,
                    ed: cfg.range - 1,
                },
            };
            record_feature_corr(self.gpu, list, &a)?;
        }
        let tape = self.mlp(list, MlpKind::FeatureWeight, &self.p.feature_weight, &corr.buffer, 9)?;
        let fw = (0..self.b).map(|b| crop(self.gpu, list, &tape.out.buf, tape.out.offset + b * 9 * hw, (9, self.h, self.w)));
        let fw = fw.collect();
        Ok((tape, fw))
    }

    fn mlp(&self, list: &mut CommandList, kind: MlpKind, params: &MlpParams, x: &Arc<GpuBuffer>, d: usize) -> Result<MlpTape> {
        let blk = block(kind, &self.p.cfg);
        let x = volume_map(x, 0, [self.b, blk.groups, d, self.h, self.w]);
        let a = MlpForward {
            block: blk,
            x: &x,
            params,
            update_running: self.update_running,
        };
        record_mlp_forward(self.gpu, list, &a)
    }
}

impl Ctx<'_> {
    /// Hypotheses of item `b` (before, after propagation).
    fn hypotheses(&self, list: &mut CommandList, prev: Option<&GpuTensor>, prop: Option<&GpuTensor>, b: usize) -> (GpuTensor, GpuTensor) {
        let (cfg, gpu) = (self.p.cfg, self.gpu);
        let params = gpu.uniform(&pm_params(self.inp, &cfg, b).bytes());
        let ns = if prev.is_none() { INIT_SAMPLES } else { cfg.samples };
        let mut hi = HypothesisInputs {
            params: &params,
            prev_depth: prev,
            prop_offsets: None,
            samples: ns,
            prop_dilation: cfg.range,
        };
        let pre = gpu.tensor(&[ns, self.h, self.w]);
        record_hypotheses(gpu, list, &hi, &pre, self.shape());
        // DDL: no propagation at the initialisation, nor on stage 1.
        let Some(off) = prop.filter(|_| prev.is_some()) else {
            return (pre.clone(), pre);
        };
        let np = cfg.prop_neighbors;
        let item = crop(gpu, list, &off.buffer, b * 2 * np * self.hw(), (2 * np, self.h, self.w));
        hi.prop_offsets = Some(&item);
        let hyp = gpu.tensor(&[ns + np, self.h, self.w]);
        record_hypotheses(gpu, list, &hi, &hyp, self.shape());
        (pre, hyp)
    }

    /// Every source view's warped features of item `b`.
    pub(crate) fn warped(&self, list: &mut CommandList, hyp: &GpuTensor, b: usize) -> Result<Vec<GpuTensor>> {
        let (cfg, hw, nh) = (self.p.cfg, self.hw(), hyp.shape[0]);
        let shape = WarpShape {
            w: self.w,
            h: self.h,
            nh,
            c: cfg.channels,
        };
        (1..self.inp.views)
            .map(|v| {
                let f = dense(&self.inp.features[v][cfg.stage - 1])?;
                let src = crop(self.gpu, list, &f.buffer, b * cfg.channels * hw, (cfg.channels, self.h, self.w));
                let rows = warp_rows(self.inp.proj[cfg.stage - 1], self.inp.views, b, v)?;
                let wf = self.gpu.tensor(&[cfg.channels, nh, self.h, self.w]);
                record_warp_train(
                    self.gpu,
                    list,
                    &WarpTrain {
                        rows,
                        src: &src,
                        hyp,
                        shape,
                    },
                    &wf,
                )?;
                Ok(wf)
            })
            .collect()
    }

    fn corr(&self, list: &mut CommandList, wf: &GpuTensor, vw: At, out: At, (view, mode): (usize, CorrMode), b: usize) -> Result<()> {
        let cfg = self.p.cfg;
        let shape = CorrShape {
            hw: self.hw(),
            nh: wf.shape[1],
            c: cfg.channels,
            g: cfg.groups,
            nv: self.nv,
        };
        let fr = At {
            buf: &self.fr.buffer,
            off: b * cfg.channels * self.hw(),
        };
        record_corr_train(
            self.gpu,
            list,
            &CorrTrain {
                wf,
                fr,
                vw,
                out,
                view,
                mode,
                shape,
            },
        )
    }

    /// Stage 3's view weights: one pixel-wise call per source view over the batch.
    fn view_weights(&self, list: &mut CommandList, wf: &[Vec<GpuTensor>], nh: usize) -> Result<(Vec<GpuTensor>, Vec<MlpTape>)> {
        let (g, hw) = (self.p.cfg.groups, self.hw());
        let vw: Vec<GpuTensor> = (0..self.b).map(|_| self.gpu.tensor(&[self.nv, self.h, self.w])).collect();
        let net = self
            .p
            .pixel_wise
            .as_ref()
            .ok_or_else(|| Error::Invalid("stage_train_gpu: no pixel-wise net".into()))?;
        let dummy = self.gpu.dummy_storage();
        let mut tapes = Vec::new();
        for v in 0..self.nv {
            let sim = self.gpu.tensor(&[self.b * g * nh * hw]);
            for (b, views) in wf.iter().enumerate() {
                let out = At {
                    buf: &sim.buffer,
                    off: b * g * nh * hw,
                };
                self.corr(list, &views[v], At { buf: &dummy, off: 0 }, out, (v, CorrMode::Sim), b)?;
            }
            let tape = self.mlp(list, MlpKind::PixelWise, net, &sim.buffer, nh)?;
            for (b, t) in vw.iter().enumerate() {
                let y = At {
                    buf: &tape.out.buf,
                    off: tape.out.offset + b * nh * hw,
                };
                record_view_weight_train(self.gpu, list, y, At::of(t), (hw, nh, self.nv, v))?;
            }
            tapes.push(tape);
        }
        Ok((vw, tapes))
    }

    /// View aggregation of every item into `[B, G, NH, HW]`.
    fn aggregate(&self, list: &mut CommandList, wf: &[Vec<GpuTensor>], vw: &[GpuTensor], nh: usize) -> Result<GpuTensor> {
        let (g, hw) = (self.p.cfg.groups, self.hw());
        let agg = self.gpu.tensor(&[self.b, g, nh, hw]);
        for (b, views) in wf.iter().enumerate() {
            for (v, w) in views.iter().enumerate() {
                let mode = match v {
                    _ if v + 1 == self.nv => CorrMode::Last,
                    0 => CorrMode::First,
                    _ => CorrMode::Add,
                };
                let out = At {
                    buf: &agg.buffer,
                    off: b * g * nh * hw,
                };
                self.corr(list, w, At::of(&vw[b]), out, (v, mode), b)?;
            }
        }
        Ok(agg)
    }
}

impl Ctx<'_> {
    /// One iteration from the previous depth per item (`None` at the initialisation).
    fn iteration(&self, list: &mut CommandList, st: &mut GpuStageTape, prev: Option<&[GpuTensor]>, inverse: bool) -> Result<GpuIterTape> {
        let (cfg, gpu) = (self.p.cfg, self.gpu);
        let (mut pre, mut hyp, mut wf) = (vec![], vec![], vec![]);
        for b in 0..self.b {
            let (pb, hb) = self.hypotheses(list, prev.map(|d| &d[b]), st.prop_offsets.as_ref(), b);
            wf.push(self.warped(list, &hb, b)?);
            pre.push(pb);
            hyp.push(hb);
        }
        let nh = hyp[0].shape[0];
        if st.view_weights.is_empty() {
            (st.view_weights, st.pixel_wise) = self.view_weights(list, &wf, nh)?;
        }
        let agg = self.aggregate(list, &wf, &st.view_weights, nh)?;
        drop(wf);
        let similarity = self.mlp(list, MlpKind::Similarity, &self.p.similarity, &agg.buffer, nh)?;
        let (mut prob, mut depth) = (vec![], vec![]);
        for (b, hb) in hyp.iter().enumerate() {
            let params = gpu.uniform(&pm_params(self.inp, &cfg, b).bytes());
            let cost = crop(
                gpu,
                list,
                &similarity.out.buf,
                similarity.out.offset + b * nh * self.hw(),
                (nh, self.h, self.w),
            );
            let eval = crop(gpu, list, &st.eval_offsets.buffer, b * 18 * self.hw(), (18, self.h, self.w));
            let inputs = ScoreInputs {
                hyp: hb,
                cost: &cost,
                fw: &st.fw[b],
                eval: EvalOffsets {
                    offsets: &eval,
                    dilation: cfg.range - 1,
                },
            };
            let (pr, d) = (gpu.tensor(&[nh, self.h, self.w]), gpu.tensor(&[self.h, self.w]));
            let reg = Regression {
                sigma: cfg.interval_scale,
                inverse,
            };
            record_score(
                gpu,
                list,
                &params,
                &inputs,
                reg,
                &ScoreOutputs { prob: &pr, depth: &d },
                self.shape(),
            );
            prob.push(pr);
            depth.push(d);
        }
        Ok(GpuIterTape {
            nh,
            pre,
            hyp,
            agg,
            similarity,
            prob,
            depth,
        })
    }
}

/// Records one stage; `prev`: the upsampled (depth `[H, W]`, view weights
/// `[V - 1, H, W]`) per item of the coarser stage, `None` at stage 3.
pub fn record_stage_forward(
    gpu: &Gpu,
    list: &mut CommandList,
    p: &GpuStageParams,
    inp: &StageBatch<Fmap>,
    prev: Option<(&[GpuTensor], &[GpuTensor])>,
    update_running: bool,
) -> Result<GpuStageTape> {
    let cfg = p.cfg;
    let ctx = Ctx {
        update_running,
        ..Ctx::new(gpu, p, inp)?
    };
    let (h, w) = (ctx.h, ctx.w);
    let eval_offsets = ctx.offsets(list, &p.eval)?;
    let (feature_weight, fw) = ctx.feature_weights(list, &eval_offsets)?;
    let prop_offsets = p.propa.as_ref().map(|c| ctx.offsets(list, c)).transpose()?;
    let mut st = GpuStageTape {
        stage: cfg.stage,
        h,
        w,
        prop_offsets,
        eval_offsets,
        feature_weight,
        fw,
        pixel_wise: vec![],
        view_weights: prev.map_or(vec![], |(_, vw)| vw.to_vec()),
        iters: vec![],
    };
    let mut depth: Option<Vec<GpuTensor>> = prev.map(|(d, _)| d.to_vec());
    for t in 0..cfg.iterations {
        let inverse = cfg.stage == 1 && t + 1 == cfg.iterations;
        let it = ctx.iteration(list, &mut st, depth.as_deref(), inverse)?;
        depth = Some(it.depth.clone());
        st.iters.push(it);
    }
    Ok(st)
}

/// Records stages 3, 2, 1 in train mode; the tapes in that order (index 0 = stage 3).
/// `params` as [`upload_stage_params`] returns them; with `update_running` every
/// MLP call updates its BatchNorm running statistics, as the original's forward.
pub fn record_patchmatch_forward(
    gpu: &Gpu,
    list: &mut CommandList,
    params: &[GpuStageParams],
    inp: &StageBatch<Fmap>,
    update_running: bool,
) -> Result<Vec<GpuStageTape>> {
    check_batch(inp)?;
    if inp.views < 3 {
        return Err(Error::Invalid(format!(
            "stage_train_gpu: `features` holds {} views, the device path needs 3 or more",
            inp.views
        )));
    }
    let mut tapes: Vec<GpuStageTape> = Vec::new();
    let mut prev: Option<(Vec<GpuTensor>, Vec<GpuTensor>)> = None;
    for s in [3usize, 2, 1] {
        let p = stage_params(params, s, |p| p.cfg.stage)?;
        let st = record_stage_forward(gpu, list, p, inp, prev.as_ref().map(|(d, v)| (&d[..], &v[..])), update_running)?;
        let last = &st.iters.last().expect("a stage has iterations").depth;
        let up = |t: &GpuTensor, list: &mut CommandList| upsample_nearest_x2(gpu, list, t);
        let depth = last.iter().map(|d| up(d, list)).collect();
        prev = Some((depth, st.view_weights.iter().map(|v| up(v, list)).collect()));
        tapes.push(st);
    }
    Ok(tapes)
}
