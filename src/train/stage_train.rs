//! The train-mode forward of DDL-MVS's three PatchMatch stages (issue 19
//! item 2, docs/training-full.md "One PatchMatch stage"): the CPU twin,
//! composed from the training twins of `nn::patchmatch_train`,
//! `nn::mlp_train` and `conv_train`, generic over [`Real`].
//!
//! Train mode: every MLP's BatchNorm takes batch statistics over the batch ×
//! hypotheses (or neighbours) × pixels of its call (one call per iteration
//! for the similarity net, one per stage for the feature-weight net, one per
//! source view for the pixel-wise net), the stratified draws are fixed, and
//! DDL's control flow holds: no propagation at stage 3's first iteration,
//! view weights computed there only, the detached depth upsampled (nearest)
//! between stages. The tape keeps what the backward needs.

use crate::error::{Error, Result};
use crate::io::checkpoint::StateDict;
use crate::model::patchmatch::{INIT_SAMPLES, STAGES, StageConfig};
use crate::model::projection::{Mat4f, invert_f32, mul_f32};
use crate::nn::conv_train::{ConvGeom, conv_forward_t};
use crate::nn::mixture::Real;
use crate::nn::mlp_train::{MlpBlock, MlpHost, MlpHostTape, MlpKind, mlp_forward_t};
use crate::nn::patchmatch_ops::{PmParams, PmShape, hypotheses_cpu};
use crate::nn::patchmatch_train::{
    AggShape, CorrShape, FwShape, PropShape, RegressShape, WarpShape, aggregate_score_t, aggregate_t, depth_weights_cpu, feature_corr_t,
    propagate_t, regress_t, view_corr_t, view_weight_t, warp_train_t,
};
use crate::nn::{ConvKind, Shaped};

/// A 3x3 dilated offset convolution's weight `[cout, C, 3, 3]` and bias.
#[derive(Clone, Debug)]
pub struct OffsetConv<T> {
    pub weight: Vec<T>,
    pub bias: Vec<T>,
}

/// One stage's learnable parameters on the host.
#[derive(Clone, Debug)]
pub struct StageParams<T> {
    pub cfg: StageConfig,
    /// `propa_conv` (stages 3 and 2: the propagation offsets), `eval_conv`.
    pub propa: Option<OffsetConv<T>>,
    pub eval: OffsetConv<T>,
    /// `feature_weight_net`, `evaluation.similarity_net` and (stage 3 only)
    /// `evaluation.pixel_wise_net`.
    pub feature_weight: MlpHost<T>,
    pub similarity: MlpHost<T>,
    pub pixel_wise: Option<MlpHost<T>>,
}

pub(crate) fn tensor<T: Real>(sd: &StateDict, name: &str, len: usize) -> Result<Vec<T>> {
    let t = sd
        .get(name)
        .ok_or_else(|| Error::Invalid(format!("stage_train: tensor `{name}` is missing")))?;
    if t.data.len() != len {
        return Err(Error::Invalid(format!(
            "stage_train: tensor `{name}` holds {} values, expected {len}",
            t.data.len()
        )));
    }
    Ok(t.data.iter().map(|&v| T::of(v)).collect())
}

pub(crate) fn offset_geom(cfg: &StageConfig, cout: usize) -> ConvGeom {
    let d = cfg.range;
    ConvGeom {
        cin: cfg.channels,
        cout,
        kind: ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: d,
            dil: d,
        },
        bias: true,
    }
}

fn offset_conv<T: Real>(sd: &StateDict, name: &str, g: &ConvGeom) -> Result<OffsetConv<T>> {
    Ok(OffsetConv {
        weight: tensor(sd, &format!("{name}.weight"), g.weight_len())?,
        bias: tensor(sd, &format!("{name}.bias"), g.cout)?,
    })
}

/// The block's learnable tensors at `stage`, as host layers.
pub fn mlp_params<T: Real>(sd: &StateDict, block: &MlpBlock, stage: usize) -> Result<MlpHost<T>> {
    let mut flat = Vec::new();
    for t in block.learnable() {
        flat.extend(tensor::<T>(sd, &format!("{}.{}", block.prefix(stage), t.name), t.len)?);
    }
    Ok(MlpHost::from_flat(block, &flat))
}

pub(crate) fn block(kind: MlpKind, cfg: &StageConfig) -> MlpBlock {
    MlpBlock { kind, groups: cfg.groups }
}

impl<T: Real> StageParams<T> {
    /// Stage `cfg.stage`'s tensors of a DDL-MVS state dict (names without `module.`).
    pub fn from_state(sd: &StateDict, cfg: StageConfig) -> Result<Self> {
        let (s, p) = (cfg.stage, format!("patchmatch_{}", cfg.stage));
        let propa = match cfg.prop_neighbors {
            0 => None,
            n => Some(offset_conv(sd, &format!("{p}.propa_conv"), &offset_geom(&cfg, 2 * n))?),
        };
        let pixel_wise = match s {
            3 => Some(mlp_params(sd, &block(MlpKind::PixelWise, &cfg), s)?),
            _ => None,
        };
        Ok(StageParams {
            cfg,
            propa,
            eval: offset_conv(sd, &format!("{p}.eval_conv"), &offset_geom(&cfg, 18))?,
            feature_weight: mlp_params(sd, &block(MlpKind::FeatureWeight, &cfg), s)?,
            similarity: mlp_params(sd, &block(MlpKind::Similarity, &cfg), s)?,
            pixel_wise,
        })
    }
}

/// Stages 3, 2, 1's parameters (index 0 = stage 1, as [`STAGES`]).
pub fn all_stage_params<T: Real>(sd: &StateDict) -> Result<Vec<StageParams<T>>> {
    STAGES.iter().map(|&cfg| StageParams::from_state(sd, cfg)).collect()
}

/// What the three stages read, for a batch of `b` reference views with
/// `views - 1` source views each.
pub struct StageBatch<'a, F> {
    pub b: usize,
    pub views: usize,
    /// `features[v][s - 1]`: FeatureNet's stage-`s` features of view `v`
    /// (0 = the reference), planar `[B, C, H/2^s, W/2^s]`.
    pub features: &'a [[F; 3]],
    /// `proj[s - 1]`: projection matrices `[B, V, 4, 4]` at stage `s`.
    pub proj: [&'a [f32]; 3],
    pub depth_min: &'a [f32],
    pub depth_max: &'a [f32],
    /// The stratified initialisation's fixed draw (0.5 in the references).
    pub jitter: f32,
    /// `(h, w)` of stage 1 (the stage-0 image's half size).
    pub size1: (usize, usize),
}

/// A feature map's element count (host vector or device map).
pub trait Elements {
    fn elements(&self) -> usize;
}

impl<T> Elements for Vec<T> {
    fn elements(&self) -> usize {
        self.len()
    }
}

impl Elements for crate::nn::fmap::Fmap {
    fn elements(&self) -> usize {
        if self.is_dense() { self.b * self.c * self.h * self.w } else { 0 }
    }
}

/// One iteration's tape.
#[derive(Clone, Debug)]
pub struct IterTape<T> {
    /// Hypotheses per pixel this iteration.
    pub nh: usize,
    /// Hypotheses before propagation `[B, NS, HW]` (what the warp-free part recomputes from).
    pub pre: Vec<f32>,
    /// The (sorted) hypotheses `[B, NH, HW]`; the warp's volumes are recomputed from them.
    pub hyp: Vec<T>,
    /// View-aggregated correlations `[B, G, NH, HW]` (the similarity net's input).
    pub agg: Vec<T>,
    /// The similarity net's forward (its output: the cost `[B, NH, HW]`).
    pub similarity: MlpHostTape<T>,
    /// Depth weights `[B, NH, 9, HW]` (detached constants).
    pub dw: Vec<f32>,
    /// The spatially aggregated score and its softmax over hypotheses, `[B, NH, HW]`.
    pub score: Vec<T>,
    pub prob: Vec<T>,
    /// The regressed depth `[B, HW]`.
    pub depth: Vec<T>,
}

/// One stage's tape.
#[derive(Clone, Debug)]
pub struct StageTape<T> {
    /// The stage (3, 2, 1) and its map size.
    pub stage: usize,
    pub h: usize,
    pub w: usize,
    /// The offset convolutions' outputs: `[B, 2P, HW]` (stages 3, 2) and `[B, 18, HW]`.
    pub prop_offsets: Option<Vec<T>>,
    pub eval_offsets: Vec<T>,
    /// The feature-weight net's forward, once per stage (its input: the
    /// correlation of the reference features at the evaluation positions).
    pub feature_weight: MlpHostTape<T>,
    /// `[B, 9, HW]`.
    pub fw: Vec<T>,
    /// One pixel-wise net call per source view (stage 3).
    pub pixel_wise: Vec<MlpHostTape<T>>,
    /// The view weights this stage used, `[B, V - 1, HW]` (stage 3's own,
    /// else the upsampled, detached stage-3 ones).
    pub view_weights: Vec<T>,
    pub iters: Vec<IterTape<T>>,
}

/// Geometry of one stage of one batch.
#[derive(Clone, Copy)]
pub(crate) struct Geo {
    pub(crate) b: usize,
    pub(crate) nv: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) hw: usize,
}

pub(crate) fn item<T: Clone>(v: &[T], b: usize, per: usize) -> &[T] {
    &v[b * per..(b + 1) * per]
}

pub(crate) fn detach<T: Real>(v: &[T]) -> Vec<f32> {
    v.iter().map(|x| x.to_f32()).collect()
}

pub(crate) fn conv_offsets<T: Real>(c: &OffsetConv<T>, cfg: &StageConfig, fr: &[T], g: Geo) -> Vec<T> {
    let geom = offset_geom(cfg, c.bias.len());
    conv_forward_t(&geom, fr, (g.b, g.h, g.w), &c.weight, Some(&c.bias))
}

/// `[R | t]` rows of `P_src · P_ref⁻¹` for item `b`, source view `v` (1-based).
pub(crate) fn warp_rows(proj: &[f32], views: usize, b: usize, v: usize) -> Result<[[f32; 4]; 3]> {
    let mat = |i: usize| -> Mat4f {
        let m = &proj[(b * views + i) * 16..][..16];
        std::array::from_fn(|r| std::array::from_fn(|c| m[r * 4 + c]))
    };
    let inv = invert_f32(&mat(0)).ok_or_else(|| Error::Invalid(format!("stage_train: `proj` of item {b}: reference is singular")))?;
    let m = mul_f32(&mat(v), &inv);
    Ok([m[0], m[1], m[2]])
}

pub(crate) fn pm_params<F>(inp: &StageBatch<F>, cfg: &StageConfig, b: usize) -> PmParams {
    PmParams::new(inp.depth_min[b], inp.depth_max[b], cfg.interval_scale, Some(inp.jitter), 0)
}

/// The feature-weight sampling's shape at a stage.
pub(crate) fn fw_shape(cfg: &StageConfig, g: Geo) -> FwShape {
    FwShape {
        w: g.w,
        h: g.h,
        c: cfg.channels,
        g: cfg.groups,
        ed: cfg.range - 1,
    }
}

/// Feature weights of the stage: `sigmoid(MLP(corr(sample_B(Fr), Fr)))`, one call over the batch.
pub(crate) fn feature_weights<T: Real>(p: &StageParams<T>, fr: &[T], eval: &[T], g: Geo) -> MlpHostTape<T> {
    let cfg = p.cfg;
    let s = fw_shape(&cfg, g);
    let mut corr = Vec::new();
    for b in 0..g.b {
        let f = detach(item(fr, b, cfg.channels * g.hw));
        corr.extend(feature_corr_t(&f, item(eval, b, 18 * g.hw), s));
    }
    mlp_forward_t(&block(MlpKind::FeatureWeight, &cfg), &p.feature_weight, &corr, g.b, 9 * g.hw)
}

/// Hypotheses of item `b`: (before propagation, after).
fn hypotheses<T: Real>(
    p: &StageParams<T>,
    inp: &StageBatch<Vec<T>>,
    prev: Option<&[f32]>,
    prop: Option<&[T]>,
    g: Geo,
    b: usize,
) -> (Vec<f32>, Vec<T>) {
    let cfg = p.cfg;
    let shape = PmShape {
        h: g.h,
        w: g.w,
        c: cfg.channels,
        g: cfg.groups,
    };
    let ns = if prev.is_none() { INIT_SAMPLES } else { cfg.samples };
    let prev_b = prev.map(|d| item(d, b, g.hw));
    let pre = hypotheses_cpu(&pm_params(inp, &cfg, b), prev_b, &[], shape, ns, 0, cfg.range);
    // DDL: no propagation at the initialisation, nor on stage 1.
    let hyp = match prop.filter(|_| prev.is_some()) {
        Some(off) => {
            let np = cfg.prop_neighbors;
            let s = PropShape {
                w: g.w,
                h: g.h,
                ns,
                np,
                pd: cfg.range,
            };
            propagate_t(&pre, item(off, b, 2 * np * g.hw), s)
        }
        None => pre.iter().map(|&v| T::of(v)).collect(),
    };
    (pre, hyp)
}

/// Every source view's warped features `[C, NH, HW]` of item `b`.
pub(crate) fn warped<T: Real>(
    inp: &StageBatch<Vec<T>>,
    cfg: &StageConfig,
    hyp: &[f32],
    nh: usize,
    g: Geo,
    b: usize,
) -> Result<Vec<Vec<T>>> {
    let s = WarpShape {
        w: g.w,
        h: g.h,
        nh,
        c: cfg.channels,
    };
    let per = cfg.channels * g.hw;
    (1..inp.views)
        .map(|v| {
            let rows = warp_rows(inp.proj[cfg.stage - 1], inp.views, b, v)?;
            Ok(warp_train_t(&rows, item(&inp.features[v][cfg.stage - 1], b, per), hyp, s))
        })
        .collect()
}

/// Stage 3's view weights `[B, V - 1, HW]`: one pixel-wise call per source view over the batch.
pub(crate) fn view_weights<T: Real>(p: &StageParams<T>, fr: &[T], wf: &[Vec<Vec<T>>], nh: usize, g: Geo) -> (Vec<T>, Vec<MlpHostTape<T>>) {
    let cfg = p.cfg;
    let s = CorrShape {
        hw: g.hw,
        nh,
        c: cfg.channels,
        g: cfg.groups,
        nv: g.nv,
    };
    let net = p.pixel_wise.as_ref().expect("stage 3 has a pixel-wise net");
    let mut vw = vec![T::of(0.0); g.b * g.nv * g.hw];
    let mut tapes = Vec::new();
    for v in 0..g.nv {
        let mut sim = Vec::new();
        for (b, views) in wf.iter().enumerate() {
            sim.extend(view_corr_t(&views[v], item(fr, b, cfg.channels * g.hw), s));
        }
        let tape = mlp_forward_t(&block(MlpKind::PixelWise, &cfg), net, &sim, g.b, nh * g.hw);
        for b in 0..g.b {
            let w = view_weight_t(item(&tape.out, b, nh * g.hw), g.hw, nh);
            vw[(b * g.nv + v) * g.hw..][..g.hw].copy_from_slice(&w);
        }
        tapes.push(tape);
    }
    (vw, tapes)
}

/// An iteration's hypotheses (before and after propagation) and aggregated correlations.
struct Aggregated<T> {
    pre: Vec<f32>,
    hyp: Vec<T>,
    agg: Vec<T>,
    nh: usize,
}

/// What every iteration of a stage reads.
pub(crate) struct StageCtx<'a, T> {
    pub(crate) p: &'a StageParams<T>,
    pub(crate) inp: &'a StageBatch<'a, Vec<T>>,
    /// Reference features `[B, C, HW]`.
    pub(crate) fr: &'a [T],
    pub(crate) g: Geo,
}

impl<T: Real> StageCtx<'_, T> {
    pub(crate) fn agg_shape(&self, nh: usize, b: usize) -> AggShape {
        let cfg = self.p.cfg;
        AggShape {
            w: self.g.w,
            h: self.g.h,
            nh,
            ed: cfg.range - 1,
            inv_dmax: 1.0 / self.inp.depth_max[b],
            inv_dmin: 1.0 / self.inp.depth_min[b],
            sigma: cfg.interval_scale,
        }
    }

    /// Hypotheses, warps, (stage 3's first iteration) view weights and the
    /// view aggregation of every item: (pre, hyp, agg), each over the batch.
    fn aggregate(&self, st: &mut StageTape<T>, prev: Option<&[f32]>) -> Result<Aggregated<T>> {
        let (cfg, g) = (self.p.cfg, self.g);
        let (mut pre, mut hyp, mut wf) = (Vec::new(), Vec::new(), Vec::new());
        for b in 0..g.b {
            let (pb, hb) = hypotheses(self.p, self.inp, prev, st.prop_offsets.as_deref(), g, b);
            let nh = hb.len() / g.hw;
            wf.push(warped(self.inp, &cfg, &detach(&hb), nh, g, b)?);
            pre.extend(pb);
            hyp.extend(hb);
        }
        let nh = hyp.len() / (g.b * g.hw);
        if st.view_weights.is_empty() {
            (st.view_weights, st.pixel_wise) = view_weights(self.p, self.fr, &wf, nh, g);
        }
        let s = CorrShape {
            hw: g.hw,
            nh,
            c: cfg.channels,
            g: cfg.groups,
            nv: g.nv,
        };
        let mut agg = Vec::new();
        for (b, views) in wf.iter().enumerate() {
            let fr = item(self.fr, b, cfg.channels * g.hw);
            agg.extend(aggregate_t(views, fr, item(&st.view_weights, b, g.nv * g.hw), s));
        }
        Ok(Aggregated { pre, hyp, agg, nh })
    }

    /// One iteration from the previous (detached) depth, `None` at the initialisation.
    fn iteration(&self, st: &mut StageTape<T>, prev: Option<&[f32]>, inverse: bool) -> Result<IterTape<T>> {
        let (cfg, g) = (self.p.cfg, self.g);
        let Aggregated { pre, hyp, agg, nh } = self.aggregate(st, prev)?;
        let similarity = mlp_forward_t(&block(MlpKind::Similarity, &cfg), &self.p.similarity, &agg, g.b, nh * g.hw);
        let (mut dw, mut score, mut prob, mut depth) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let per = nh * g.hw;
        for b in 0..g.b {
            let s = self.agg_shape(nh, b);
            let (hb, eval) = (item(&hyp, b, per), item(&st.eval_offsets, b, 18 * g.hw));
            let dwb = depth_weights_cpu(&detach(hb), &detach(eval), s);
            let sb = aggregate_score_t(item(&similarity.out, b, per), item(&st.fw, b, 9 * g.hw), eval, &dwb, s);
            let (pb, db) = regress_t(&sb, hb, RegressShape { b: 1, nh, hw: g.hw }, inverse);
            dw.extend(dwb);
            score.extend(sb);
            prob.extend(pb);
            depth.extend(db);
        }
        Ok(IterTape {
            nh,
            pre,
            hyp,
            agg,
            similarity,
            dw,
            score,
            prob,
            depth,
        })
    }
}

/// Nearest x2 upsampling of `[n, h, w]` planes.
pub fn upsample_nearest2<T: Copy>(x: &[T], n: usize, h: usize, w: usize) -> Vec<T> {
    let mut y = Vec::with_capacity(4 * x.len());
    for i in 0..n {
        for r in 0..2 * h {
            y.extend((0..2 * w).map(|c| x[(i * h + r / 2) * w + c / 2]));
        }
    }
    y
}

/// One stage: set-up (offsets, feature weights), then its iterations.
/// `prev`: the upsampled, detached (depth `[B, HW]`, view weights `[B, V - 1, HW]`) of
/// the coarser stage; `None` at stage 3.
pub fn stage_forward_t<T: Real>(p: &StageParams<T>, inp: &StageBatch<Vec<T>>, prev: Option<(&[f32], &[f32])>) -> Result<StageTape<T>> {
    let cfg = p.cfg;
    let scale = 1 << (cfg.stage - 1);
    let (h, w) = (inp.size1.0 / scale, inp.size1.1 / scale);
    let g = Geo {
        b: inp.b,
        nv: inp.views - 1,
        h,
        w,
        hw: h * w,
    };
    let fr = &inp.features[0][cfg.stage - 1];
    let eval_offsets = conv_offsets(&p.eval, &cfg, fr, g);
    let feature_weight = feature_weights(p, fr, &eval_offsets, g);
    let mut st = StageTape {
        stage: cfg.stage,
        h,
        w,
        prop_offsets: p.propa.as_ref().map(|c| conv_offsets(c, &cfg, fr, g)),
        eval_offsets,
        fw: feature_weight.out.clone(),
        feature_weight,
        pixel_wise: vec![],
        view_weights: prev.map_or(vec![], |(_, vw)| vw.iter().map(|&v| T::of(v)).collect()),
        iters: vec![],
    };
    let ctx = StageCtx { p, inp, fr, g };
    let mut depth: Option<Vec<f32>> = prev.map(|(d, _)| d.to_vec());
    for t in 0..cfg.iterations {
        let inverse = cfg.stage == 1 && t + 1 == cfg.iterations;
        let it = ctx.iteration(&mut st, depth.as_deref(), inverse)?;
        depth = Some(detach(&it.depth));
        st.iters.push(it);
    }
    Ok(st)
}

/// Checks the batch's shapes, naming the tensor that does not fit.
pub(crate) fn check_batch<F: Elements>(inp: &StageBatch<F>) -> Result<()> {
    let bad = |name: &str, what: String| Err(Error::Invalid(format!("stage_train: `{name}` {what}")));
    let (b, v, (h1, w1)) = (inp.b, inp.views, inp.size1);
    if v < 2 || h1 % 4 != 0 || w1 % 4 != 0 || h1 == 0 || w1 == 0 {
        return bad(
            "features",
            format!("need 2 or more views and a stage-1 size divisible by 4 ({v} views, {h1}x{w1})"),
        );
    }
    if inp.depth_min.len() != b || inp.depth_max.len() != b {
        return bad("depth_min/depth_max", format!("must hold {b} values"));
    }
    for (s, proj) in inp.proj.iter().enumerate() {
        if proj.len() != b * v * 16 {
            return bad(
                &format!("proj.stage_{}", s + 1),
                format!("holds {} values, expected [{b}, {v}, 4, 4]", proj.len()),
            );
        }
    }
    if inp.features.len() != v {
        return bad("features", format!("holds {} views, expected {v}", inp.features.len()));
    }
    for (vi, f) in inp.features.iter().enumerate() {
        for (s, cfg) in STAGES.iter().enumerate() {
            let want = b * cfg.channels * (h1 >> s) * (w1 >> s);
            if f[s].elements() != want {
                return bad(
                    &format!("features[{vi}].stage_{}", s + 1),
                    format!("holds {} values, expected {want}", f[s].elements()),
                );
            }
        }
    }
    Ok(())
}

/// Stage `s`'s entry of `params` (either side's), or an error.
pub(crate) fn stage_params<P>(params: &[P], s: usize, stage_of: fn(&P) -> usize) -> Result<&P> {
    params
        .iter()
        .find(|p| stage_of(p) == s)
        .ok_or_else(|| Error::Invalid(format!("stage_train: `params` has no parameters for stage {s}")))
}

/// Stages 3, 2, 1 in train mode; the tapes in that order (index 0 = stage 3).
pub fn patchmatch_forward_t<T: Real>(params: &[StageParams<T>], inp: &StageBatch<Vec<T>>) -> Result<Vec<StageTape<T>>> {
    check_batch(inp)?;
    let mut tapes: Vec<StageTape<T>> = Vec::new();
    let mut prev: Option<(Vec<f32>, Vec<f32>)> = None;
    for s in [3usize, 2, 1] {
        let p = stage_params(params, s, |p| p.cfg.stage)?;
        let st = stage_forward_t(p, inp, prev.as_ref().map(|(d, v)| (&d[..], &v[..])))?;
        let (b, nv) = (inp.b, inp.views - 1);
        let last = detach(&st.iters.last().expect("a stage has iterations").depth);
        prev = Some((
            upsample_nearest2(&last, b, st.h, st.w),
            upsample_nearest2(&detach(&st.view_weights), b * nv, st.h, st.w),
        ));
        tapes.push(st);
    }
    Ok(tapes)
}
