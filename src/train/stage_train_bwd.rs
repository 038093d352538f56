//! The backward of the backbone (issue 19 item 4, docs/training-full.md "One
//! PatchMatch stage"): the CPU twin, from the five PatchMatch depth
//! gradients back through every iteration of the three stages to the stage
//! parameters and the features, then through FeatureNet's five view calls.
//! Generic over [`Real`]; it reads the tapes of
//! [`crate::train::stage_train::patchmatch_forward_t`].
//!
//! The original's detach points hold: no gradient between iterations or
//! stages (the hypotheses and the coarser stage's depth and view weights are
//! constants), `Fr` detached in the feature-weight path, the depth weights
//! constant, the warp grid without gradient (the warp differentiates in the
//! source features only). Within an iteration the gradient runs regression →
//! spatial aggregation (→ cost, feature weights, evaluation offsets) →
//! similarity MLP → view aggregation / correlation (→ warped source features,
//! `Fr`, and at stage 3's first iteration the view weights → pixel-wise net →
//! the per-view correlations) → warp (→ source features); the regression's
//! hypothesis gradient goes through the propagation's sort to the
//! propagation offsets. Per stage the feature weights' gradient goes through
//! `feature_weight_net` and the (detached-`Fr`) sampling to the evaluation
//! offsets, and both offset convolutions back to `Fr`.

use crate::error::{Error, Result};
use crate::model::patchmatch::StageConfig;
use crate::nn::conv_train::conv_backward_t;
use crate::nn::featurenet_train::{FeatHostTape, featurenet_backward_t, learnable};
use crate::nn::mixture::Real;
use crate::nn::mlp_train::{MlpBlock, MlpHost, MlpKind, mlp_backward_t, mlp_forward_t};
use crate::nn::patchmatch_train::{
    CorrShape, CorrelationHost, PropShape, RegressShape, WarpShape, aggregate_bwd_t, aggregate_score_t, aggregate_t, correlation_bwd_t,
    feature_weights_bwd_t, propagate_t, propagation_bwd_t, regress_bwd_t, regress_t, view_corr_bwd_t, view_weight_bwd_t, warp_bwd_t,
};
use crate::train::stage_train::{
    Geo, IterTape, OffsetConv, StageBatch, StageCtx, StageParams, StageTape, block, conv_offsets, detach, feature_weights, fw_shape, item,
    offset_geom, view_weights, warp_rows, warped,
};

/// Every view's feature gradients, `[v][s - 1]` (planar `[B, C, H/2^s, W/2^s]`).
pub type ViewFeatureGrads<T> = Vec<[Vec<T>; 3]>;

/// One stage's parameter gradients, in its parameters' shape (`cfg` their stage's).
pub type StageGrads<T> = StageParams<T>;

fn named_mlp<T: Real>(out: &mut Vec<(String, Vec<T>)>, b: &MlpBlock, stage: usize, g: &MlpHost<T>) {
    let flat = g.flat();
    let mut at = 0;
    for t in b.learnable() {
        out.push((format!("{}.{}", b.prefix(stage), t.name), flat[at..at + t.len].to_vec()));
        at += t.len;
    }
}

impl<T: Real> StageParams<T> {
    /// The tensors (parameters or gradients) named as the state dict's (`patchmatch_s.*`).
    pub fn named(&self) -> Vec<(String, Vec<T>)> {
        let (s, groups, mut out) = (self.cfg.stage, self.cfg.groups, Vec::new());
        let conv = |out: &mut Vec<(String, Vec<T>)>, name: &str, c: &OffsetConv<T>| {
            out.push((format!("patchmatch_{s}.{name}.weight"), c.weight.clone()));
            out.push((format!("patchmatch_{s}.{name}.bias"), c.bias.clone()));
        };
        if let Some(c) = &self.propa {
            conv(&mut out, "propa_conv", c);
        }
        conv(&mut out, "eval_conv", &self.eval);
        let mlp = |kind| MlpBlock { kind, groups };
        named_mlp(&mut out, &mlp(MlpKind::FeatureWeight), s, &self.feature_weight);
        named_mlp(&mut out, &mlp(MlpKind::Similarity), s, &self.similarity);
        if let Some(p) = &self.pixel_wise {
            named_mlp(&mut out, &mlp(MlpKind::PixelWise), s, p);
        }
        out
    }
}

fn add_into<T: Real>(acc: &mut [T], x: &[T]) {
    acc.iter_mut().zip(x).for_each(|(a, &v)| *a += v);
}

fn zeros<T: Real>(n: usize) -> Vec<T> {
    vec![T::of(0.0); n]
}

/// What a stage's backward accumulates over its iterations, planar over the batch.
struct Acc<T> {
    /// `[B, 18, HW]`, `[B, 2P, HW]`, `[B, 9, HW]`.
    deval: Vec<T>,
    dprop: Vec<T>,
    dfw: Vec<T>,
    /// The reference features' gradient `[B, C, HW]`, then one per source view.
    dfeat: Vec<Vec<T>>,
    /// Packed MLP gradients ([`MlpHost::flat`]).
    similarity: Vec<T>,
    pixel_wise: Vec<T>,
}

fn geo<T>(inp: &StageBatch<Vec<T>>, st: &StageTape<T>) -> Geo {
    Geo {
        b: inp.b,
        nv: inp.views - 1,
        h: st.h,
        w: st.w,
        hw: st.h * st.w,
    }
}

/// The propagation of an iteration with `nh` hypotheses after it.
fn prop_shape(cfg: &StageConfig, g: Geo, nh: usize) -> PropShape {
    PropShape {
        w: g.w,
        h: g.h,
        ns: nh - cfg.prop_neighbors,
        np: cfg.prop_neighbors,
        pd: cfg.range,
    }
}

fn corr_shape(cfg: &StageConfig, g: Geo, nh: usize) -> CorrShape {
    CorrShape {
        hw: g.hw,
        nh,
        c: cfg.channels,
        g: cfg.groups,
        nv: g.nv,
    }
}

struct Back<'a, T> {
    ctx: StageCtx<'a, T>,
    st: &'a StageTape<T>,
}

impl<T: Real> Back<'_, T> {
    fn corr_shape(&self, nh: usize) -> CorrShape {
        corr_shape(&self.ctx.p.cfg, self.ctx.g, nh)
    }

    /// Regression, spatial aggregation and propagation of every item: the cost's
    /// gradient `[B, NH, HW]`; feature weights', offsets' gradients added to `acc`.
    fn score_bwd(&self, it: &IterTape<T>, ddepth: &[T], inverse: bool, acc: &mut Acc<T>) -> Vec<T> {
        let (cfg, g, nh) = (self.ctx.p.cfg, self.ctx.g, it.nh);
        let (hw, per) = (g.hw, nh * g.hw);
        let mut dcost = Vec::with_capacity(g.b * per);
        for b in 0..g.b {
            let hb = item(&it.hyp, b, per);
            let (ds, dh) = regress_bwd_t(
                item(&it.prob, b, per),
                hb,
                item(ddepth, b, hw),
                RegressShape { b: 1, nh, hw },
                inverse,
            );
            let eval = item(&self.st.eval_offsets, b, 18 * hw);
            let cost = item(&it.similarity.out, b, per);
            let ag = aggregate_bwd_t(
                cost,
                item(&self.st.fw, b, 9 * hw),
                eval,
                item(&it.dw, b, 9 * per),
                &ds,
                self.ctx.agg_shape(nh, b),
            );
            add_into(&mut acc.dfw[b * 9 * hw..][..9 * hw], &ag.dfw);
            add_into(&mut acc.deval[b * 18 * hw..][..18 * hw], &ag.doffsets);
            dcost.extend(ag.dcost);
            if let Some(off) = self.st.prop_offsets.as_ref().filter(|_| it.pre.len() < it.hyp.len()) {
                let s = prop_shape(&cfg, g, nh);
                let doff = propagation_bwd_t(item(&it.pre, b, s.ns * hw), item(off, b, 2 * s.np * hw), &dh, s);
                add_into(&mut acc.dprop[b * 2 * s.np * hw..][..2 * s.np * hw], &doff);
            }
        }
        dcost
    }

    /// Stage 3's first iteration: view weights → pixel-wise net → per-view
    /// correlations, added to `dwf[b][v]` and `dfr[b]`.
    fn view_weight_bwd(&self, wf: &[Vec<Vec<T>>], dvw: &[T], nh: usize, dwf: &mut [Vec<Vec<T>>], dfr: &mut [Vec<T>], acc: &mut Acc<T>) {
        let (cfg, g) = (self.ctx.p.cfg, self.ctx.g);
        let (s, per, c) = (self.corr_shape(nh), nh * g.hw, cfg.channels);
        let net = self.ctx.p.pixel_wise.as_ref().expect("stage 3 has a pixel-wise net");
        for (v, tape) in self.st.pixel_wise.iter().enumerate() {
            let mut dy = Vec::with_capacity(g.b * per);
            for b in 0..g.b {
                dy.extend(view_weight_bwd_t(
                    item(&tape.out, b, per),
                    &dvw[(b * g.nv + v) * g.hw..][..g.hw],
                    g.hw,
                    nh,
                ));
            }
            let (dsim, gp) = mlp_backward_t(&block(MlpKind::PixelWise, &cfg), net, tape, &dy);
            add_into(&mut acc.pixel_wise, &gp.flat());
            for b in 0..g.b {
                let fr = item(self.ctx.fr, b, c * g.hw);
                view_corr_bwd_t(item(&dsim, b, cfg.groups * per), &wf[b][v], fr, s, &mut dwf[b][v], &mut dfr[b]);
            }
        }
    }

    /// Similarity MLP, correlation, (view weights) and warp of one iteration.
    fn corr_bwd(&self, it: &IterTape<T>, dcost: &[T], view_weights: bool, acc: &mut Acc<T>) -> Result<()> {
        let (cfg, g, nh) = (self.ctx.p.cfg, self.ctx.g, it.nh);
        let (s, per, c, hw) = (self.corr_shape(nh), nh * g.hw, cfg.channels, g.hw);
        let (dagg, gs) = mlp_backward_t(&block(MlpKind::Similarity, &cfg), &self.ctx.p.similarity, &it.similarity, dcost);
        add_into(&mut acc.similarity, &gs.flat());
        let (mut wfs, mut dwfs, mut dfrs) = (vec![], vec![], vec![]);
        let mut dvw = zeros(g.b * g.nv * hw);
        for b in 0..g.b {
            let hyp = detach(item(&it.hyp, b, per));
            let wf = warped(self.ctx.inp, &cfg, &hyp, nh, g, b)?;
            let mut dfr = zeros(c * hw);
            let mut dwf = vec![];
            for (v, w) in wf.iter().enumerate() {
                let h = CorrelationHost {
                    dagg: item(&dagg, b, cfg.groups * per),
                    agg: item(&it.agg, b, cfg.groups * per),
                    vw: item(&self.st.view_weights, b, g.nv * hw),
                    wf: w,
                    fr: item(self.ctx.fr, b, c * hw),
                };
                let (d, dv) = correlation_bwd_t(&h, s, v, v == 0, &mut dfr);
                dvw[(b * g.nv + v) * hw..][..hw].copy_from_slice(&dv);
                dwf.push(d);
            }
            wfs.push(wf);
            dwfs.push(dwf);
            dfrs.push(dfr);
        }
        if view_weights {
            self.view_weight_bwd(&wfs, &dvw, nh, &mut dwfs, &mut dfrs, acc);
        }
        let ws = WarpShape { w: g.w, h: g.h, nh, c };
        for (b, (dwf, dfr)) in dwfs.iter().zip(&dfrs).enumerate() {
            add_into(&mut acc.dfeat[0][b * c * hw..][..c * hw], dfr);
            let hyp = detach(item(&it.hyp, b, per));
            for (v, d) in dwf.iter().enumerate() {
                let rows = warp_rows(self.ctx.inp.proj[cfg.stage - 1], self.ctx.inp.views, b, v + 1)?;
                warp_bwd_t(&rows, d, &hyp, ws, true, &mut acc.dfeat[v + 1][b * c * hw..][..c * hw]);
            }
        }
        Ok(())
    }

    /// Feature weights (detached `Fr`) and both offset convolutions, after the iterations.
    fn offsets_bwd(&self, acc: &mut Acc<T>) -> (OffsetConv<T>, Option<OffsetConv<T>>, MlpHost<T>) {
        let (p, g) = (self.ctx.p, self.ctx.g);
        let (cfg, hw, fr) = (p.cfg, g.hw, self.ctx.fr);
        let (dcorr, gfw) = mlp_backward_t(
            &block(MlpKind::FeatureWeight, &cfg),
            &p.feature_weight,
            &self.st.feature_weight,
            &acc.dfw,
        );
        let s = fw_shape(&cfg, g);
        for b in 0..g.b {
            let (frb, eval) = (detach(item(fr, b, cfg.channels * hw)), item(&self.st.eval_offsets, b, 18 * hw));
            let dc = item(&dcorr, b, cfg.groups * 9 * hw);
            feature_weights_bwd_t(&frb, eval, dc, s, true, &mut acc.deval[b * 18 * hw..][..18 * hw]);
        }
        let mut conv = |c: &OffsetConv<T>, dy: &[T]| {
            let [dx, weight, bias] = conv_backward_t(&offset_geom(&cfg, c.bias.len()), fr, dy, (g.b, g.h, g.w), &c.weight);
            add_into(&mut acc.dfeat[0], &dx);
            OffsetConv { weight, bias }
        };
        let eval = conv(&p.eval, &acc.deval);
        let dprop = std::mem::take(&mut acc.dprop);
        let propa = p.propa.as_ref().map(|c| conv(c, &dprop));
        (eval, propa, gfw)
    }
}

/// One stage's backward from its iterations' depth gradients `ddepth[t]` `[B, HW]`:
/// the parameter gradients and the features' gradients (`[0]` the reference,
/// then the source views; planar `[B, C, HW]`).
pub fn stage_backward_t<T: Real>(
    p: &StageParams<T>,
    inp: &StageBatch<Vec<T>>,
    st: &StageTape<T>,
    ddepth: &[&[T]],
) -> Result<(StageGrads<T>, Vec<Vec<T>>)> {
    let cfg = p.cfg;
    if ddepth.len() != st.iters.len() {
        return Err(Error::Invalid(format!(
            "stage_train_bwd: stage {} has {} iterations, {} depth gradients given",
            cfg.stage,
            st.iters.len(),
            ddepth.len()
        )));
    }
    let g = geo(inp, st);
    let fr = &inp.features[0][cfg.stage - 1];
    let n = |per: usize| zeros::<T>(g.b * per * g.hw);
    let mut acc = Acc {
        deval: n(18),
        dprop: n(2 * cfg.prop_neighbors),
        dfw: n(9),
        dfeat: (0..inp.views).map(|_| n(cfg.channels)).collect(),
        similarity: zeros(p.similarity.flat().len()),
        pixel_wise: zeros(p.pixel_wise.as_ref().map_or(0, |m| m.flat().len())),
    };
    let back = Back {
        ctx: StageCtx { p, inp, fr, g },
        st,
    };
    for (t, (it, dd)) in st.iters.iter().zip(ddepth).enumerate() {
        if dd.len() != g.b * g.hw {
            return Err(Error::Invalid(format!(
                "stage_train_bwd: stage {} iteration {t}: depth gradient holds {} values, expected {}",
                cfg.stage,
                dd.len(),
                g.b * g.hw
            )));
        }
        let inverse = cfg.stage == 1 && t + 1 == cfg.iterations;
        let dcost = back.score_bwd(it, dd, inverse, &mut acc);
        let vw = t == 0 && !st.pixel_wise.is_empty();
        back.corr_bwd(it, &dcost, vw, &mut acc)?;
    }
    let (eval, propa, feature_weight) = back.offsets_bwd(&mut acc);
    let b = |kind| block(kind, &cfg);
    let grads = StageGrads {
        cfg,
        propa,
        eval,
        feature_weight,
        similarity: MlpHost::from_flat(&b(MlpKind::Similarity), &acc.similarity),
        pixel_wise: p
            .pixel_wise
            .as_ref()
            .map(|_| MlpHost::from_flat(&b(MlpKind::PixelWise), &acc.pixel_wise)),
    };
    Ok((grads, acc.dfeat))
}

/// Stages 3, 2, 1's backward from the five depth gradients in the forward's
/// order (stage 3's iterations, then stage 2's, then stage 1's): the stage
/// gradients (stage 3 first) and every view's feature gradients
/// `dfeat[v][s - 1]` (planar `[B, C, H/2^s, W/2^s]`).
pub fn patchmatch_backward_t<T: Real>(
    params: &[StageParams<T>],
    inp: &StageBatch<Vec<T>>,
    tapes: &[StageTape<T>],
    ddepth: &[Vec<T>],
) -> Result<(Vec<StageGrads<T>>, ViewFeatureGrads<T>)> {
    let mut dfeat: ViewFeatureGrads<T> = (0..inp.views).map(|_| [vec![], vec![], vec![]]).collect();
    let (mut grads, mut at) = (vec![], 0);
    for st in tapes {
        let p = params
            .iter()
            .find(|p| p.cfg.stage == st.stage)
            .ok_or_else(|| Error::Invalid(format!("stage_train_bwd: no parameters for stage {}", st.stage)))?;
        let n = st.iters.len();
        let dd: Vec<&[T]> = ddepth
            .get(at..at + n)
            .ok_or_else(|| Error::Invalid("stage_train_bwd: too few depth gradients".into()))?
            .iter()
            .map(|v| &v[..])
            .collect();
        at += n;
        let (g, df) = stage_backward_t(p, inp, st, &dd)?;
        for (v, d) in df.into_iter().enumerate() {
            dfeat[v][st.stage - 1] = d;
        }
        grads.push(g);
    }
    Ok((grads, dfeat))
}

/// FeatureNet's gradients over the view calls: each view's backward from its
/// features' gradients, summed in view order (packed, [`learnable`]'s order).
pub fn featurenet_grads_t<T: Real>(prm: &MlpHost<T>, tapes: &[FeatHostTape<T>], dfeat: &[[Vec<T>; 3]]) -> Vec<T> {
    let mut total: Vec<T> = vec![];
    for (tape, d) in tapes.iter().zip(dfeat) {
        let g = featurenet_backward_t(prm, tape, [&d[0], &d[1], &d[2]]).flat();
        if total.is_empty() {
            total = g;
        } else {
            add_into(&mut total, &g);
        }
    }
    total
}

/// FeatureNet's packed gradients named as the state dict's `feature.*` tensors.
pub fn featurenet_named<T: Real>(flat: &[T]) -> Vec<(String, Vec<T>)> {
    let mut at = 0;
    learnable()
        .into_iter()
        .map(|t| {
            at += t.len;
            (t.name, flat[at - t.len..at].to_vec())
        })
        .collect()
}

/// The stage's depths (one `[B, HW]` per iteration) with every detached
/// quantity taken from `frozen`, the tape of the same stage at the base
/// point: the hypotheses before propagation and the warp's (sorted)
/// hypotheses, the depth weights, the coarser stage's view weights, and the
/// feature-weight path's `Fr` from `base_fr`. Its derivative is what
/// [`stage_backward_t`] computes; the finite-difference check's function.
pub fn stage_depths_frozen_t<T: Real>(
    p: &StageParams<T>,
    inp: &StageBatch<Vec<T>>,
    base_fr: &[T],
    frozen: &StageTape<T>,
) -> Result<Vec<Vec<T>>> {
    let cfg = p.cfg;
    let g = geo(inp, frozen);
    let fr = &inp.features[0][cfg.stage - 1];
    let eval = conv_offsets(&p.eval, &cfg, fr, g);
    let fw = feature_weights(p, base_fr, &eval, g).out;
    let prop = p.propa.as_ref().map(|c| conv_offsets(c, &cfg, fr, g));
    let ctx = StageCtx { p, inp, fr, g };
    let mut depths = vec![];
    for (t, it) in frozen.iters.iter().enumerate() {
        let (nh, hw) = (it.nh, g.hw);
        let per = nh * hw;
        let (mut hyp, mut wf) = (vec![], vec![]);
        for b in 0..g.b {
            let frozen_hyp = detach(item(&it.hyp, b, per));
            hyp.extend(match prop.as_ref().filter(|_| it.pre.len() < it.hyp.len()) {
                Some(off) => {
                    let s = prop_shape(&cfg, g, nh);
                    propagate_t(item(&it.pre, b, s.ns * hw), item(off, b, 2 * s.np * hw), s)
                }
                None => frozen_hyp.iter().map(|&v| T::of(v)).collect(),
            });
            wf.push(warped(inp, &cfg, &frozen_hyp, nh, g, b)?);
        }
        // Stage 3's own view weights are differentiable at its first iteration only.
        let vw = match t == 0 && !frozen.pixel_wise.is_empty() {
            true => view_weights(p, fr, &wf, nh, g).0,
            false => frozen.view_weights.clone(),
        };
        let s = corr_shape(&cfg, g, nh);
        let mut agg = vec![];
        for (b, views) in wf.iter().enumerate() {
            agg.extend(aggregate_t(views, item(fr, b, cfg.channels * hw), item(&vw, b, g.nv * hw), s));
        }
        let cost = mlp_forward_t(&block(MlpKind::Similarity, &cfg), &p.similarity, &agg, g.b, per).out;
        let mut depth = vec![];
        for b in 0..g.b {
            let (e, dw) = (item(&eval, b, 18 * hw), item(&it.dw, b, 9 * per));
            let score = aggregate_score_t(item(&cost, b, per), item(&fw, b, 9 * hw), e, dw, ctx.agg_shape(nh, b));
            let inverse = cfg.stage == 1 && t + 1 == cfg.iterations;
            depth.extend(regress_t(&score, item(&hyp, b, per), RegressShape { b: 1, nh, hw }, inverse).1);
        }
        depths.push(depth);
    }
    Ok(depths)
}
