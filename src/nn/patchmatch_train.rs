//! Training backward of the PatchMatch operators (docs/training-full.md,
//! issue 19): depth regression, group-wise correlation with view
//! aggregation, and the homography warp's source-feature gradient. Each
//! kernel (shaders/train/) has a CPU twin generic over [`Real`] so that an f64
//! copy can be checked against central differences.
//!
//! Layouts are planar and of one item unless stated: features `[C, HW]`,
//! hypotheses and probabilities `[NH, HW]`, correlations `[G, NH, HW]`, warped
//! source features `[C, NH, HW]` (the training forward stores them; the
//! inference kernels fuse them away). No float atomics: every sum runs in a
//! fixed order, and the samplings' scatters are sorted into gathers.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};
use crate::nn::fmap::{uniform, uniform_blocks, word};
use crate::nn::mixture::Real;
use crate::nn::patchmatch_ops::{Taps, taps_variant_a};
use crate::nn::reduce::record_fill;

fn check_len(what: &str, name: &str, t: &GpuTensor, want: usize) -> Result<()> {
    if t.len() != want {
        return Err(Error::Invalid(format!(
            "{what}: `{name}` holds {} elements, the shape needs {want}",
            t.len()
        )));
    }
    Ok(())
}

// ---- depth regression ---------------------------------------------------------------

/// Shape of a regression: `b` items of `nh` hypotheses over `hw` pixels.
#[derive(Clone, Copy, Debug)]
pub struct RegressShape {
    pub b: usize,
    pub nh: usize,
    pub hw: usize,
}

uniform_blocks! {
    /// `struct P` of pm_regress_bwd.wgsl.
    RegressBwdParams { n: u32, hw: u32, nh: u32, inverse: u32 }
}

/// The regression backward's tensors: probabilities and hypotheses
/// `[B, NH, HW]`, the depth gradient `[B, HW]` in; score and hypothesis
/// gradients `[B, NH, HW]` out. `inverse` selects stage 1's inverse-depth
/// soft-argmax, else the depth expectation.
pub struct RegressBwd<'a> {
    pub prob: &'a GpuTensor,
    pub hyp: &'a GpuTensor,
    pub ddepth: &'a GpuTensor,
    pub dscore: &'a GpuTensor,
    pub dhyp: &'a GpuTensor,
    pub shape: RegressShape,
    pub inverse: bool,
}

/// Records shaders/train/pm_regress_bwd.wgsl.
pub fn record_regress_bwd(gpu: &Gpu, list: &mut CommandList, a: &RegressBwd) -> Result<()> {
    let RegressShape { b, nh, hw } = a.shape;
    let what = "record_regress_bwd";
    if nh < 2 {
        return Err(Error::Invalid(format!("{what}: needs at least 2 hypotheses, has {nh}")));
    }
    for (name, t) in [("prob", a.prob), ("hyp", a.hyp), ("dscore", a.dscore), ("dhyp", a.dhyp)] {
        check_len(what, name, t, b * nh * hw)?;
    }
    check_len(what, "ddepth", a.ddepth, b * hw)?;
    let p = RegressBwdParams {
        n: word(b * hw),
        hw: word(hw),
        nh: word(nh),
        inverse: a.inverse as u32,
    };
    let bindings = vec![
        uniform(gpu, &p),
        (&a.prob.buffer).into(),
        (&a.hyp.buffer).into(),
        (&a.ddepth.buffer).into(),
        (&a.dscore.buffer).into(),
        (&a.dhyp.buffer).into(),
    ];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmRegressBwd), bindings, b * hw, 0);
    Ok(())
}

/// Softmax over the hypotheses and regression (the forward, SPEC 3.3 d7-d8):
/// (prob `[B, NH, HW]`, depth `[B, HW]`) from scores and hypotheses.
pub fn regress_t<T: Real>(score: &[T], hyp: &[T], s: RegressShape, inverse: bool) -> (Vec<T>, Vec<T>) {
    let RegressShape { b, nh, hw } = s;
    let mut prob = vec![T::of(0.0); b * nh * hw];
    let mut depth = vec![T::of(0.0); b * hw];
    for (id, dep) in depth.iter_mut().enumerate() {
        let base = (id / hw) * nh * hw + id % hw;
        let at = |d: usize| base + d * hw;
        let m = (0..nh).map(|d| score[at(d)]).fold(score[base], |a, v| if v > a { v } else { a });
        let e: Vec<T> = (0..nh).map(|d| (score[at(d)] - m).exp()).collect();
        let mut es = T::of(0.0);
        e.iter().for_each(|v| es += *v);
        let mut expect = T::of(0.0);
        for d in 0..nh {
            let pr = e[d] / es;
            prob[at(d)] = pr;
            expect += if inverse { T::of(d as f32) * pr } else { pr * hyp[at(d)] };
        }
        *dep = if inverse {
            let (a, bb) = (T::of(1.0) / hyp[base], T::of(1.0) / hyp[at(nh - 1)]);
            T::of(1.0) / (a + expect / T::of((nh - 1) as f32) * (bb - a))
        } else {
            expect
        };
    }
    (prob, depth)
}

/// CPU twin of [`record_regress_bwd`]: (dscore, dhyp).
pub fn regress_bwd_t<T: Real>(prob: &[T], hyp: &[T], ddepth: &[T], s: RegressShape, inverse: bool) -> (Vec<T>, Vec<T>) {
    let RegressShape { b, nh, hw } = s;
    let mut dscore = vec![T::of(0.0); b * nh * hw];
    let mut dhyp = vec![T::of(0.0); b * nh * hw];
    for (id, &g) in ddepth.iter().enumerate().take(b * hw) {
        let base = (id / hw) * nh * hw + id % hw;
        let at = |d: usize| base + d * hw;
        let mut e = T::of(0.0);
        for d in 0..nh {
            e += if inverse {
                T::of(d as f32) * prob[at(d)]
            } else {
                prob[at(d)] * hyp[at(d)]
            };
        }
        let (a, bb) = (T::of(1.0) / hyp[base], T::of(1.0) / hyp[at(nh - 1)]);
        let t = e / T::of((nh - 1) as f32);
        let dep = T::of(1.0) / (a + t * (bb - a));
        let gu = -g * dep * dep;
        let gidx = gu * (bb - a) / T::of((nh - 1) as f32);
        for d in 0..nh {
            let pr = prob[at(d)];
            if inverse {
                dscore[at(d)] = gidx * pr * (T::of(d as f32) - e);
            } else {
                dscore[at(d)] = g * pr * (hyp[at(d)] - e);
                dhyp[at(d)] = g * pr;
            }
        }
        if inverse {
            dhyp[base] = -gu * (T::of(1.0) - t) * a * a;
            dhyp[at(nh - 1)] = -gu * t * bb * bb;
        }
    }
    (dscore, dhyp)
}

// ---- group-wise correlation and view aggregation ------------------------------------

/// Shape of a correlation: `hw` pixels, `nh` hypotheses, `c` channels in `g`
/// groups, `nv` source views.
#[derive(Clone, Copy, Debug)]
pub struct CorrShape {
    pub hw: usize,
    pub nh: usize,
    pub c: usize,
    pub g: usize,
    pub nv: usize,
}

uniform_blocks! {
    /// `struct P` of pm_correlation_bwd.wgsl.
    CorrelationBwdParams { hw: u32, nh: u32, c: u32, g: u32, nv: u32, view: u32, first: u32, want_vw: u32 }
}

/// One source view's correlation backward: `dagg`, `agg` `[G, NH, HW]`,
/// view weights `vw [V, HW]`, this view's warped features `wf [C, NH, HW]`
/// and the reference features `fr [C, HW]` in; `dwf [C, NH, HW]`, `dfr`
/// (overwritten when `first`, else added to: call the views in order) and
/// row `view` of `dvw [V, HW]` (when `want_vw`: stage 3's first iteration,
/// whose view weights are not detached) out.
pub struct CorrelationBwd<'a> {
    pub dagg: &'a GpuTensor,
    pub agg: &'a GpuTensor,
    pub vw: &'a GpuTensor,
    pub wf: &'a GpuTensor,
    pub fr: &'a GpuTensor,
    pub dwf: &'a GpuTensor,
    pub dfr: &'a GpuTensor,
    pub dvw: &'a GpuTensor,
    pub shape: CorrShape,
    pub view: usize,
    pub first: bool,
    pub want_vw: bool,
}

/// Records shaders/train/pm_correlation_bwd.wgsl.
pub fn record_correlation_bwd(gpu: &Gpu, list: &mut CommandList, a: &CorrelationBwd) -> Result<()> {
    let CorrShape { hw, nh, c, g, nv } = a.shape;
    let what = "record_correlation_bwd";
    if g == 0 || !c.is_multiple_of(g) || a.view >= nv {
        return Err(Error::Invalid(format!(
            "{what}: {c} channels in {g} groups, view {} of {nv}",
            a.view
        )));
    }
    for (name, t, n) in [
        ("dagg", a.dagg, g * nh * hw),
        ("agg", a.agg, g * nh * hw),
        ("vw", a.vw, nv * hw),
        ("wf", a.wf, c * nh * hw),
        ("fr", a.fr, c * hw),
        ("dwf", a.dwf, c * nh * hw),
        ("dfr", a.dfr, c * hw),
        ("dvw", a.dvw, nv * hw),
    ] {
        check_len(what, name, t, n)?;
    }
    let p = CorrelationBwdParams {
        hw: word(hw),
        nh: word(nh),
        c: word(c),
        g: word(g),
        nv: word(nv),
        view: word(a.view),
        first: a.first as u32,
        want_vw: a.want_vw as u32,
    };
    let mut bindings = vec![uniform(gpu, &p)];
    bindings.extend([a.dagg, a.agg, a.vw, a.wf, a.fr, a.dwf, a.dfr, a.dvw].map(|t| (&t.buffer).into()));
    list.push_kernel(gpu, KernelSpec::new(Shader::PmCorrelationBwd), bindings, hw, 0);
    Ok(())
}

/// `1e-5 + VW_0 + VW_1 + ...` at pixel `px`, in view order.
fn weight_sum<T: Real>(vw: &[T], s: CorrShape, px: usize) -> T {
    let mut sum = T::of(1e-5);
    (0..s.nv).for_each(|v| sum += vw[v * s.hw + px]);
    sum
}

/// `Sim[g, d, px]` of one view's warped features against the reference.
fn group_corr<T: Real>(wf: &[T], fr: &[T], s: CorrShape, g: usize, d: usize, px: usize) -> T {
    let cg = s.c / s.g;
    let mut sim = T::of(0.0);
    for ch in g * cg..(g + 1) * cg {
        sim += wf[(ch * s.nh + d) * s.hw + px] * fr[ch * s.hw + px];
    }
    sim / T::of(cg as f32)
}

/// One view's group-wise correlation `Sim_v [G, NH, HW]` (SPEC 3.3 d2, the
/// pixel-wise view-weight net's input) from its warped features `wf [C, NH, HW]`.
pub fn view_corr_t<T: Real>(wf: &[T], fr: &[T], s: CorrShape) -> Vec<T> {
    let mut sim = vec![T::of(0.0); s.g * s.nh * s.hw];
    for (i, v) in sim.iter_mut().enumerate() {
        *v = group_corr(wf, fr, s, i / (s.nh * s.hw), (i / s.hw) % s.nh, i % s.hw);
    }
    sim
}

/// The forward (SPEC 3.3 d2, d4): `Agg [G, NH, HW]` from every view's warped
/// features, the reference features and the view weights.
pub fn aggregate_t<T: Real>(wf: &[Vec<T>], fr: &[T], vw: &[T], s: CorrShape) -> Vec<T> {
    let mut agg = vec![T::of(0.0); s.g * s.nh * s.hw];
    for px in 0..s.hw {
        let sum = weight_sum(vw, s, px);
        for g in 0..s.g {
            for d in 0..s.nh {
                let mut acc = T::of(0.0);
                for (v, w) in wf.iter().enumerate() {
                    acc += group_corr(w, fr, s, g, d, px) * vw[v * s.hw + px];
                }
                agg[(g * s.nh + d) * s.hw + px] = acc / sum;
            }
        }
    }
    agg
}

/// Host tensors of one view's correlation backward ([`CorrelationBwd`]).
pub struct CorrelationHost<'a, T> {
    pub dagg: &'a [T],
    pub agg: &'a [T],
    pub vw: &'a [T],
    pub wf: &'a [T],
    pub fr: &'a [T],
}

/// CPU twin of [`record_correlation_bwd`]: returns (dwf, dvw row of `view`)
/// and writes (`first`) or adds to `dfr`.
pub fn correlation_bwd_t<T: Real>(h: &CorrelationHost<T>, s: CorrShape, view: usize, first: bool, dfr: &mut [T]) -> (Vec<T>, Vec<T>) {
    let CorrShape { hw, nh, c, g, .. } = s;
    let cg = c / g;
    let mut dwf = vec![T::of(0.0); c * nh * hw];
    let mut dvw = vec![T::of(0.0); hw];
    for (px, dv) in dvw.iter_mut().enumerate() {
        let sum = weight_sum(h.vw, s, px);
        let a = h.vw[view * hw + px] / sum;
        let k = a / T::of(cg as f32);
        for ch in 0..c {
            let f = h.fr[ch * hw + px];
            let mut acc = T::of(0.0);
            for d in 0..nh {
                let gd = h.dagg[((ch / cg) * nh + d) * hw + px];
                let i = (ch * nh + d) * hw + px;
                acc += gd * h.wf[i];
                dwf[i] = gd * a * f / T::of(cg as f32);
            }
            let o = ch * hw + px;
            dfr[o] = if first { acc * k } else { dfr[o] + acc * k };
        }
        let mut gv = T::of(0.0);
        for gi in 0..g {
            for d in 0..nh {
                let o = (gi * nh + d) * hw + px;
                gv += h.dagg[o] * (group_corr(h.wf, h.fr, s, gi, d, px) - h.agg[o]);
            }
        }
        *dv = gv / sum;
    }
    (dwf, dvw)
}

// ---- warping ------------------------------------------------------------------------

/// Shape of one source view's warp: a `w` x `h` plane (reference and source
/// features share it, as in DDL-MVS), `nh` hypotheses, `c` channels.
#[derive(Clone, Copy, Debug)]
pub struct WarpShape {
    pub w: usize,
    pub h: usize,
    pub nh: usize,
    pub c: usize,
}

impl WarpShape {
    fn hw(&self) -> usize {
        self.w * self.h
    }
}

uniform_blocks! {
    /// `struct P` of shaders/shared/warp_train.wgsl.
    WarpTrainParams { w: u32, h: u32, nh: u32, c: u32, n: u32, accumulate: u32, pad: [u32; 2], rows: [[f32; 4]; 3] }
}

fn warp_params(rows: &[[f32; 4]; 3], s: WarpShape, n: usize) -> WarpTrainParams {
    WarpTrainParams {
        w: word(s.w),
        h: word(s.h),
        nh: word(s.nh),
        c: word(s.c),
        n: word(n),
        accumulate: 0,
        pad: [0; 2],
        rows: *rows,
    }
}

/// Taps of hypothesis `depth` at pixel `px` as shaders/shared/warp_train.wgsl
/// computes them: variant A, four zero weights for an invalid projection.
pub fn warp_taps(rows: &[[f32; 4]; 3], px: usize, depth: f32, w: usize, h: usize) -> Taps {
    let (x, y) = ((px % w) as f32, (px / w) as f32);
    let r = |i: usize| rows[i][0] * x + rows[i][1] * y + rows[i][2];
    let q = [0, 1, 2].map(|i| r(i) * depth + rows[i][3]);
    let mut t = taps_variant_a(q[0] / q[2], q[1] / q[2], w, h);
    if q[2] <= 1e-3 {
        t.wt = [0.0; 4];
    }
    t
}

/// One source view's warp: `[R | t]` rows, its source features `src [C, HW]`
/// and the hypotheses `hyp [NH, HW]`.
pub struct WarpTrain<'a> {
    pub rows: [[f32; 4]; 3],
    pub src: &'a GpuTensor,
    pub hyp: &'a GpuTensor,
    pub shape: WarpShape,
}

/// Records shaders/train/pm_warp_train.wgsl into `wf [C, NH, HW]`.
pub fn record_warp_train(gpu: &Gpu, list: &mut CommandList, a: &WarpTrain, wf: &GpuTensor) -> Result<()> {
    let s = a.shape;
    let what = "record_warp_train";
    check_len(what, "src", a.src, s.c * s.hw())?;
    check_len(what, "hyp", a.hyp, s.nh * s.hw())?;
    check_len(what, "wf", wf, s.c * s.nh * s.hw())?;
    let n = s.nh * s.hw();
    let p = warp_params(&a.rows, s, n);
    let bindings = vec![
        uniform(gpu, &p),
        (&a.src.buffer).into(),
        (&a.hyp.buffer).into(),
        (&wf.buffer).into(),
    ];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmWarpTrain), bindings, n, (n * s.c * 4) as u64);
    Ok(())
}

/// CPU twin of [`record_warp_train`], in any precision (the taps stay f32).
pub fn warp_train_t<T: Real>(rows: &[[f32; 4]; 3], src: &[T], hyp: &[f32], s: WarpShape) -> Vec<T> {
    let hw = s.hw();
    let mut wf = vec![T::of(0.0); s.c * s.nh * hw];
    for (id, &depth) in hyp.iter().enumerate().take(s.nh * hw) {
        let t = warp_taps(rows, id % hw, depth, s.w, s.h);
        for ch in 0..s.c {
            let mut v = T::of(0.0);
            (0..4).for_each(|q| v += T::of(t.wt[q]) * src[ch * hw + t.idx[q]]);
            wf[ch * s.nh * hw + id] = v;
        }
    }
    wf
}

/// The warp's backward: hypotheses and `dwf [C, NH, HW]` in, the source
/// feature gradient `dsrc [C, HW]` out (added to when `accumulate`).
pub struct WarpBwd<'a> {
    pub rows: [[f32; 4]; 3],
    pub hyp: &'a GpuTensor,
    pub dwf: &'a GpuTensor,
    pub dsrc: &'a GpuTensor,
    pub shape: WarpShape,
    pub accumulate: bool,
}

uniform_blocks! {
    /// `struct P` of tap_gather.wgsl.
    TapGatherParams { hw: u32, nj: u32, c: u32, accumulate: u32 }
    /// `struct P` of tap_count, tap_scan, tap_place and tap_bucket_sort.wgsl.
    TapSortParams { n: u32, texels: u32, pad: [u32; 2] }
}

/// The taps of a bilinear sampling: `key` (the texel) and `wt` of one entry
/// per tap, 4 per sample, onto `texels` texels.
pub struct TapEntries {
    pub key: Arc<GpuBuffer>,
    pub wt: Arc<GpuBuffer>,
    pub entries: usize,
    pub texels: usize,
}

/// The used entries of a [`TapEntries`] grouped by texel ([`record_tap_sort`]):
/// texel s owns `sorted[start[s] .. start[s + 1]]`, ascending.
pub struct TapGroups {
    pub start: Arc<GpuBuffer>,
    pub sorted: Arc<GpuBuffer>,
}

/// A buffer of `n` 32-bit words (one at least).
fn words_buffer(gpu: &Gpu, n: usize) -> Arc<GpuBuffer> {
    gpu.buffer(n.max(1) as u64 * 4)
}

impl TapEntries {
    /// Room for the four taps of `samples` samples onto `texels` texels, or
    /// an error past what the kernels index.
    fn new(gpu: &Gpu, what: &str, samples: usize, texels: usize) -> Result<TapEntries> {
        let entries = 4 * samples;
        if entries >= u32::MAX as usize || texels >= u32::MAX as usize {
            return Err(Error::Invalid(format!("{what}: {entries} sampling taps are too many to sort")));
        }
        let (key, wt) = (words_buffer(gpu, entries), words_buffer(gpu, entries));
        Ok(TapEntries { key, wt, entries, texels })
    }
}

/// Groups the entries by texel, each group ascending by entry index:
/// integer-atomic counts (order-free), a serial prefix sum, an atomic
/// placement and a sort of every group, so the result never depends on
/// scheduling. No float atomics.
pub fn record_tap_sort(gpu: &Gpu, list: &mut CommandList, e: &TapEntries) -> TapGroups {
    let p = |n: usize| TapSortParams {
        n: word(n),
        texels: word(e.texels),
        pad: [0; 2],
    };
    let (count, cursor) = (words_buffer(gpu, e.texels), words_buffer(gpu, e.texels));
    let g = TapGroups {
        start: words_buffer(gpu, e.texels + 1),
        sorted: words_buffer(gpu, e.entries),
    };
    record_fill(gpu, list, "tap_sort", &count, 0, e.texels, 0.0);
    record_fill(gpu, list, "tap_sort", &cursor, 0, e.texels, 0.0);
    let b = vec![uniform(gpu, &p(e.entries)), (&e.key).into(), (&count).into()];
    list.push("tap_sort", KernelSpec::new(Shader::TapCount), b, e.entries, 0);
    let b = vec![uniform(gpu, &p(1)), (&count).into(), (&g.start).into()];
    list.push("tap_sort", KernelSpec::new(Shader::TapScan), b, 1, 0);
    let b = vec![
        uniform(gpu, &p(e.entries)),
        (&e.key).into(),
        (&g.start).into(),
        (&cursor).into(),
        (&g.sorted).into(),
    ];
    list.push("tap_sort", KernelSpec::new(Shader::TapPlace), b, e.entries, 0);
    let b = vec![uniform(gpu, &p(e.texels)), (&g.start).into(), (&g.sorted).into()];
    list.push("tap_sort", KernelSpec::new(Shader::TapBucketSort), b, e.texels, 0);
    g
}

/// `dsrc [C, HW] (+)= ` the scatter of `dsamp [C, NJ, HW]` through the taps,
/// once grouped by texel ([`record_tap_sort`], then tap_gather.wgsl).
fn record_tap_gather(
    gpu: &Gpu,
    list: &mut CommandList,
    e: &TapEntries,
    dsamp: &GpuTensor,
    dsrc: &GpuTensor,
    (nj, c): (usize, usize),
    accumulate: bool,
) {
    let hw = e.texels;
    let p = TapGatherParams {
        hw: word(hw),
        nj: word(nj),
        c: word(c),
        accumulate: accumulate as u32,
    };
    let g = record_tap_sort(gpu, list, e);
    let bindings = vec![
        uniform(gpu, &p),
        (&g.start).into(),
        (&g.sorted).into(),
        (&e.wt).into(),
        (&dsamp.buffer).into(),
        (&dsrc.buffer).into(),
    ];
    list.push_kernel(gpu, KernelSpec::new(Shader::TapGather), bindings, hw, (4 * nj * hw * c) as u64);
}

/// Records the warp backward: tap keys (pm_warp_keys), their grouping by
/// texel in entry order ([`record_tap_sort`]) and the per-texel gather (tap_gather).
/// No float atomics; the same inputs give the same bits.
pub fn record_warp_bwd(gpu: &Gpu, list: &mut CommandList, a: &WarpBwd) -> Result<()> {
    let s = a.shape;
    let (hw, what) = (s.hw(), "record_warp_bwd");
    check_len(what, "hyp", a.hyp, s.nh * hw)?;
    check_len(what, "dwf", a.dwf, s.c * s.nh * hw)?;
    check_len(what, "dsrc", a.dsrc, s.c * hw)?;
    let e = TapEntries::new(gpu, what, s.nh * hw, hw)?;
    let p = warp_params(&a.rows, s, s.nh * hw);
    let bindings = vec![uniform(gpu, &p), (&a.hyp.buffer).into(), (&e.key).into(), (&e.wt).into()];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmWarpKeys), bindings, s.nh * hw, 0);
    record_tap_gather(gpu, list, &e, a.dwf, a.dsrc, (s.nh, s.c), a.accumulate);
    Ok(())
}

/// CPU twin of [`record_warp_bwd`]: the scatter, in ascending entry order
/// (the order in which the gather adds each texel's run). Writes `dsrc`, or
/// adds to it when `accumulate`.
pub fn warp_bwd_t<T: Real>(rows: &[[f32; 4]; 3], dwf: &[T], hyp: &[f32], s: WarpShape, accumulate: bool, dsrc: &mut [T]) {
    let hw = s.hw();
    let mut acc = vec![T::of(0.0); s.c * hw];
    for (id, &depth) in hyp.iter().enumerate().take(s.nh * hw) {
        let t = warp_taps(rows, id % hw, depth, s.w, s.h);
        for q in (0..4).filter(|&q| t.wt[q] != 0.0) {
            for ch in 0..s.c {
                acc[ch * hw + t.idx[q]] += T::of(t.wt[q]) * dwf[ch * s.nh * hw + id];
            }
        }
    }
    for (d, a) in dsrc.iter_mut().zip(acc) {
        *d = if accumulate { *d + a } else { a };
    }
}

// ---- adaptive spatial cost aggregation -----------------------------------------------

/// Shape of a stage's aggregation: a `w` x `h` plane, `nh` hypotheses, the
/// evaluation base dilation `ed`, the depth range in inverse depth and the
/// interval scale `sigma` of the depth weights.
#[derive(Clone, Copy, Debug)]
pub struct AggShape {
    pub w: usize,
    pub h: usize,
    pub nh: usize,
    pub ed: usize,
    pub inv_dmax: f32,
    pub inv_dmin: f32,
    pub sigma: f32,
}

impl AggShape {
    fn hw(&self) -> usize {
        self.w * self.h
    }
}

uniform_blocks! {
    /// `struct P` of pm_aggregate_bwd.wgsl.
    AggregateBwdParams { w: u32, h: u32, nh: u32, ed: u32, inv_dmax: f32, inv_dmin: f32, sigma: f32, pad: u32 }
    /// `struct P` of pm_sample_keys.wgsl.
    SampleKeysParams { w: u32, h: u32, nk: u32, ed: u32, n: u32, pad: [u32; 3] }
}

/// The aggregation backward's tensors: hypotheses and costs `[NH, HW]`,
/// feature weights `[9, HW]`, evaluation offsets `[18, HW]` and the score
/// gradient `[NH, HW]` in; the gradients of the cost `[NH, HW]`, of the
/// feature weights `[9, HW]` and of the offsets `[18, HW]` out (overwritten).
pub struct AggregateBwd<'a> {
    pub hyp: &'a GpuTensor,
    pub cost: &'a GpuTensor,
    pub fw: &'a GpuTensor,
    pub offsets: &'a GpuTensor,
    pub dscore: &'a GpuTensor,
    pub dcost: &'a GpuTensor,
    pub dfw: &'a GpuTensor,
    pub doffsets: &'a GpuTensor,
    pub shape: AggShape,
}

/// Records the aggregation backward: pm_aggregate_bwd (per pixel: the
/// sampled-cost, feature-weight and offset gradients), then the cost's
/// input gradient through the sorted evaluation taps (pm_sample_keys,
/// [`record_tap_sort`], tap_gather).
pub fn record_aggregate_bwd(gpu: &Gpu, list: &mut CommandList, a: &AggregateBwd) -> Result<()> {
    let s = a.shape;
    let (hw, nh, what) = (s.hw(), s.nh, "record_aggregate_bwd");
    for (name, t, n) in [
        ("hyp", a.hyp, nh * hw),
        ("cost", a.cost, nh * hw),
        ("fw", a.fw, 9 * hw),
        ("offsets", a.offsets, 18 * hw),
        ("dscore", a.dscore, nh * hw),
        ("dcost", a.dcost, nh * hw),
        ("dfw", a.dfw, 9 * hw),
        ("doffsets", a.doffsets, 18 * hw),
    ] {
        check_len(what, name, t, n)?;
    }
    let dsn = gpu.tensor(&[nh, 9, hw]);
    let p = AggregateBwdParams {
        w: word(s.w),
        h: word(s.h),
        nh: word(nh),
        ed: word(s.ed),
        inv_dmax: s.inv_dmax,
        inv_dmin: s.inv_dmin,
        sigma: s.sigma,
        pad: 0,
    };
    let mut bindings = vec![uniform(gpu, &p)];
    bindings.extend([a.hyp, a.cost, a.fw, a.offsets, a.dscore, &dsn, a.dfw, a.doffsets].map(|t| (&t.buffer).into()));
    list.push_kernel(
        gpu,
        KernelSpec::new(Shader::PmAggregateBwd),
        bindings,
        hw,
        (hw * nh * 9 * 16) as u64,
    );
    let e = TapEntries::new(gpu, what, 9 * hw, hw)?;
    let p = SampleKeysParams {
        w: word(s.w),
        h: word(s.h),
        nk: 9,
        ed: word(s.ed),
        n: word(9 * hw),
        pad: [0; 3],
    };
    let bindings = vec![uniform(gpu, &p), (&a.offsets.buffer).into(), (&e.key).into(), (&e.wt).into()];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmSampleKeys), bindings, 9 * hw, 0);
    record_tap_gather(gpu, list, &e, &dsn, a.dcost, (9, nh), false);
    Ok(())
}

/// A variant-B sample in any precision: taps, fractions and d(u, v)/d(x, y)
/// (0 where the position was clamped), as shaders/shared/sample_b.wgsl.
struct SampleT<T> {
    idx: [usize; 4],
    wt: [T; 4],
    fx: T,
    fy: T,
    gx: T,
    gy: T,
}

fn sample_b_t<T: Real>(px: T, py: T, w: usize, h: usize) -> SampleT<T> {
    let (one, half) = (T::of(1.0), T::of(0.5));
    let (fw, fh) = (T::of(w as f32), T::of(h as f32));
    let xn = px / ((fw - one) / T::of(2.0)) - one;
    let yn = py / ((fh - one) / T::of(2.0)) - one;
    let ur = (xn + one) * (fw / T::of(2.0)) - half;
    let vr = (yn + one) * (fh / T::of(2.0)) - half;
    let clampt = |x: T, hi: T| {
        if x < T::of(0.0) {
            T::of(0.0)
        } else if x > hi {
            hi
        } else {
            x
        }
    };
    let (u, v) = (clampt(ur, fw - one), clampt(vr, fh - one));
    let inside = |x: T, hi: T| x >= T::of(0.0) && x <= hi;
    let gx = if inside(ur, fw - one) { fw / (fw - one) } else { T::of(0.0) };
    let gy = if inside(vr, fh - one) { fh / (fh - one) } else { T::of(0.0) };
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let base = [(one - fx) * (one - fy), fx * (one - fy), (one - fx) * fy, fx * fy];
    let (ix, iy) = (x0.to_f32() as i64, y0.to_f32() as i64);
    let mut s = SampleT {
        idx: [0; 4],
        wt: [T::of(0.0); 4],
        fx,
        fy,
        gx,
        gy,
    };
    for (q, &bw) in base.iter().enumerate() {
        let (cx, cy) = (ix + (q % 2) as i64, iy + (q / 2) as i64);
        let ok = cx >= 0 && cx < w as i64 && cy >= 0 && cy < h as i64;
        s.wt[q] = if ok { bw } else { T::of(0.0) };
        s.idx[q] = cy.clamp(0, h as i64 - 1) as usize * w + cx.clamp(0, w as i64 - 1) as usize;
    }
    s
}

/// Evaluation neighbour k of pixel px sampled at its learned position.
fn eval_sample<T: Real>(offsets: &[T], s: AggShape, px: usize, k: usize) -> SampleT<T> {
    let hw = s.hw();
    let (dy, dx) = crate::nn::patchmatch_ops::grid9(k);
    let x = T::of((px % s.w) as f32) + (T::of(dx * s.ed as f32) + offsets[2 * k * hw + px]);
    let y = T::of((px / s.w) as f32) + (T::of(dy * s.ed as f32) + offsets[(2 * k + 1) * hw + px]);
    sample_b_t(x, y, s.w, s.h)
}

fn sampled<T: Real>(t: &SampleT<T>, plane: &[T]) -> T {
    let mut v = T::of(0.0);
    (0..4).for_each(|q| v += t.wt[q] * plane[t.idx[q]]);
    v
}

/// The depth weights DW `[NH, 9, HW]` as pm_score computes them (f32; the
/// original detaches them, so they are constants of the backward).
pub fn depth_weights_cpu(hyp: &[f32], offsets: &[f32], s: AggShape) -> Vec<f32> {
    let (hw, nh) = (s.hw(), s.nh);
    let norm = |d: f32| (1.0 / d - s.inv_dmax) / (s.inv_dmin - s.inv_dmax);
    let mut dw = vec![0f32; nh * 9 * hw];
    for px in 0..hw {
        for k in 0..9 {
            let t = eval_sample(offsets, s, px, k);
            for d in 0..nh {
                let plane = &hyp[d * hw..(d + 1) * hw];
                let xn: f32 = (0..4).map(|q| t.wt[q] * norm(plane[t.idx[q]])).sum();
                let r = ((xn - norm(plane[px])).abs() / s.sigma).clamp(0.0, 4.0);
                dw[(d * 9 + k) * hw + px] = 1.0 / (1.0 + (-(4.0 - 2.0 * r)).exp());
            }
        }
    }
    dw
}

/// The aggregated score `[NH, HW]` (pre-softmax) from costs, feature
/// weights, offsets and fixed depth weights: the forward the backward differentiates.
pub fn aggregate_score_t<T: Real>(cost: &[T], fw: &[T], offsets: &[T], dw: &[f32], s: AggShape) -> Vec<T> {
    let hw = s.hw();
    let mut score = vec![T::of(0.0); s.nh * hw];
    for px in 0..hw {
        let taps: Vec<SampleT<T>> = (0..9).map(|k| eval_sample(offsets, s, px, k)).collect();
        for d in 0..s.nh {
            let (mut z, mut ssum) = (T::of(0.0), T::of(0.0));
            for (k, t) in taps.iter().enumerate() {
                let wk = T::of(dw[(d * 9 + k) * hw + px]) * fw[k * hw + px];
                z += wk;
                ssum += wk * sampled(t, &cost[d * hw..(d + 1) * hw]);
            }
            score[d * hw + px] = ssum / z;
        }
    }
    score
}

/// Gradients of the aggregation: cost `[NH, HW]`, feature weights `[9, HW]`, offsets `[18, HW]`.
pub struct AggregateGrads<T> {
    pub dcost: Vec<T>,
    pub dfw: Vec<T>,
    pub doffsets: Vec<T>,
}

/// CPU twin of [`record_aggregate_bwd`] (DW from [`depth_weights_cpu`]). The
/// cost gradient is scattered in ascending tap-entry order, the order of
/// tap_gather.
pub fn aggregate_bwd_t<T: Real>(cost: &[T], fw: &[T], offsets: &[T], dw: &[f32], dscore: &[T], s: AggShape) -> AggregateGrads<T> {
    let (hw, nh) = (s.hw(), s.nh);
    let zero = T::of(0.0);
    let mut g = AggregateGrads {
        dcost: vec![zero; nh * hw],
        dfw: vec![zero; 9 * hw],
        doffsets: vec![zero; 18 * hw],
    };
    let mut dsn = vec![zero; nh * 9 * hw];
    for px in 0..hw {
        let taps: Vec<SampleT<T>> = (0..9).map(|k| eval_sample(offsets, s, px, k)).collect();
        for d in 0..nh {
            let plane = &cost[d * hw..(d + 1) * hw];
            let wk = |k: usize| T::of(dw[(d * 9 + k) * hw + px]) * fw[k * hw + px];
            let sn: Vec<T> = taps.iter().map(|t| sampled(t, plane)).collect();
            let (mut z, mut ssum) = (zero, zero);
            (0..9).for_each(|k| {
                z += wk(k);
                ssum += wk(k) * sn[k];
            });
            let (score, gd) = (ssum / z, dscore[d * hw + px]);
            for (k, t) in taps.iter().enumerate() {
                let ds = gd * (wk(k) / z);
                dsn[(d * 9 + k) * hw + px] = ds;
                g.dfw[k * hw + px] += gd * T::of(dw[(d * 9 + k) * hw + px]) * (sn[k] - score) / z;
                let c = t.idx.map(|i| plane[i]);
                let du = (T::of(1.0) - t.fy) * (c[1] - c[0]) + t.fy * (c[3] - c[2]);
                let dv = (T::of(1.0) - t.fx) * (c[2] - c[0]) + t.fx * (c[3] - c[1]);
                g.doffsets[2 * k * hw + px] += ds * du * t.gx;
                g.doffsets[(2 * k + 1) * hw + px] += ds * dv * t.gy;
            }
        }
    }
    for k in 0..9 {
        for px in 0..hw {
            let t = eval_sample(offsets, s, px, k);
            for q in (0..4).filter(|&q| t.wt[q] != zero) {
                for d in 0..nh {
                    g.dcost[d * hw + t.idx[q]] += t.wt[q] * dsn[(d * 9 + k) * hw + px];
                }
            }
        }
    }
    g
}

/// d(sample)/d(position) of a sample whose tap values are `c`, as
/// `position_grad` in shaders/shared/sample_b.wgsl.
fn position_grad_t<T: Real>(t: &SampleT<T>, c: [T; 4]) -> (T, T) {
    let one = T::of(1.0);
    let du = (one - t.fy) * (c[1] - c[0]) + t.fy * (c[3] - c[2]);
    let dv = (one - t.fx) * (c[2] - c[0]) + t.fx * (c[3] - c[1]);
    (du * t.gx, dv * t.gy)
}

// ---- adaptive propagation -------------------------------------------------------------

/// Shape of a stage's propagation: a `w` x `h` plane, `ns` perturbed and
/// `np` propagated hypotheses (`ns + np <= 32`, `np <= 16`), dilation `pd`.
#[derive(Clone, Copy, Debug)]
pub struct PropShape {
    pub w: usize,
    pub h: usize,
    pub ns: usize,
    pub np: usize,
    pub pd: usize,
}

uniform_blocks! {
    /// `struct P` of pm_propagation_bwd.wgsl.
    PropagationBwdParams { w: u32, h: u32, ns: u32, np: u32, pd: u32, pad: [u32; 3] }
}

/// The propagation backward's tensors: the perturbed hypotheses `pre [NS, HW]`
/// (record_hypotheses with no propagation), the offsets `[2P, HW]` and the
/// gradient of the sorted hypotheses `[NS + P, HW]` in; the offsets'
/// gradient `[2P, HW]` out (overwritten).
pub struct PropagationBwd<'a> {
    pub pre: &'a GpuTensor,
    pub offsets: &'a GpuTensor,
    pub dhyp: &'a GpuTensor,
    pub doffsets: &'a GpuTensor,
    pub shape: PropShape,
}

/// Records shaders/train/pm_propagation_bwd.wgsl.
pub fn record_propagation_bwd(gpu: &Gpu, list: &mut CommandList, a: &PropagationBwd) -> Result<()> {
    let s = a.shape;
    let (hw, what) = (s.w * s.h, "record_propagation_bwd");
    if s.np == 0 || s.np > 16 || s.ns + s.np > 32 || s.ns < 2 {
        return Err(Error::Invalid(format!(
            "{what}: {} perturbed and {} propagated hypotheses (1..=16 propagated, at most 32 in all)",
            s.ns, s.np
        )));
    }
    check_len(what, "pre", a.pre, s.ns * hw)?;
    check_len(what, "offsets", a.offsets, 2 * s.np * hw)?;
    check_len(what, "dhyp", a.dhyp, (s.ns + s.np) * hw)?;
    check_len(what, "doffsets", a.doffsets, 2 * s.np * hw)?;
    let p = PropagationBwdParams {
        w: word(s.w),
        h: word(s.h),
        ns: word(s.ns),
        np: word(s.np),
        pd: word(s.pd),
        pad: [0; 3],
    };
    let mut bindings = vec![uniform(gpu, &p)];
    bindings.extend([a.pre, a.offsets, a.dhyp, a.doffsets].map(|t| (&t.buffer).into()));
    list.push_kernel(gpu, KernelSpec::new(Shader::PmPropagationBwd), bindings, hw, 0);
    Ok(())
}

/// Propagation neighbour j of pixel px sampled at its learned position.
fn prop_sample<T: Real>(offsets: &[T], s: PropShape, px: usize, j: usize) -> SampleT<T> {
    let hw = s.w * s.h;
    let scale = if j >= 8 { 2.0 } else { 1.0 } * s.pd as f32;
    let (dy, dx) = crate::nn::patchmatch_ops::ring8(j % 8);
    let x = T::of((px % s.w) as f32) + (T::of(dx * scale) + offsets[2 * j * hw + px]);
    let y = T::of((px / s.w) as f32) + (T::of(dy * scale) + offsets[(2 * j + 1) * hw + px]);
    sample_b_t(x, y, s.w, s.h)
}

/// The unsorted hypotheses of a pixel: `pre`, then the propagated ones.
fn prop_values<T: Real>(pre: &[f32], offsets: &[T], s: PropShape, px: usize) -> (Vec<T>, Vec<SampleT<T>>) {
    let hw = s.w * s.h;
    let mid = &pre[(s.ns / 2) * hw..(s.ns / 2 + 1) * hw];
    let mut v: Vec<T> = (0..s.ns).map(|i| T::of(pre[i * hw + px])).collect();
    let taps: Vec<SampleT<T>> = (0..s.np).map(|j| prop_sample(offsets, s, px, j)).collect();
    for t in &taps {
        let mut x = T::of(0.0);
        (0..4)
            .filter(|&q| t.wt[q] != T::of(0.0))
            .for_each(|q| x += t.wt[q] * T::of(mid[t.idx[q]]));
        v.push(x);
    }
    (v, taps)
}

/// The forward: the sorted hypotheses `[NS + P, HW]` (stable ascending sort,
/// as pm_hypotheses' insertion sort) from `pre` and the offsets.
pub fn propagate_t<T: Real>(pre: &[f32], offsets: &[T], s: PropShape) -> Vec<T> {
    let hw = s.w * s.h;
    let mut out = vec![T::of(0.0); (s.ns + s.np) * hw];
    for px in 0..hw {
        let (mut v, _) = prop_values(pre, offsets, s, px);
        v.sort_by(|a, b| a.partial_cmp(b).expect("finite hypotheses"));
        v.iter().enumerate().for_each(|(i, x)| out[i * hw + px] = *x);
    }
    out
}

/// CPU twin of [`record_propagation_bwd`]: the offsets' gradient `[2P, HW]`.
pub fn propagation_bwd_t<T: Real>(pre: &[f32], offsets: &[T], dhyp: &[T], s: PropShape) -> Vec<T> {
    let hw = s.w * s.h;
    let mid = &pre[(s.ns / 2) * hw..(s.ns / 2 + 1) * hw];
    let mut doff = vec![T::of(0.0); 2 * s.np * hw];
    for px in 0..hw {
        let (v, taps) = prop_values(pre, offsets, s, px);
        for (j, t) in taps.iter().enumerate() {
            let o = s.ns + j;
            let rank = (0..v.len()).filter(|&i| v[i] < v[o] || (i < o && v[i] == v[o])).count();
            let (gx, gy) = position_grad_t(t, t.idx.map(|i| T::of(mid[i])));
            doff[2 * j * hw + px] = gx * dhyp[rank * hw + px];
            doff[(2 * j + 1) * hw + px] = gy * dhyp[rank * hw + px];
        }
    }
    doff
}

// ---- feature weights --------------------------------------------------------------------

/// Shape of a stage's feature weights: a `w` x `h` plane, `c` channels in `g`
/// groups, evaluation base dilation `ed`.
#[derive(Clone, Copy, Debug)]
pub struct FwShape {
    pub w: usize,
    pub h: usize,
    pub c: usize,
    pub g: usize,
    pub ed: usize,
}

uniform_blocks! {
    /// `struct P` of pm_feature_weights_bwd.wgsl.
    FeatureWeightsBwdParams { w: u32, h: u32, c: u32, g: u32, ed: u32, accumulate: u32, pad: [u32; 2] }
}

/// The feature-weight sampling's backward: the (detached) reference features
/// `fr [C, HW]`, the evaluation offsets `[18, HW]` and the gradient at the
/// MLP's input `dcorr [G, 9, HW]` in; the offsets' gradient `[18, HW]` out
/// (added to when `accumulate`).
pub struct FeatureWeightsBwd<'a> {
    pub fr: &'a GpuTensor,
    pub offsets: &'a GpuTensor,
    pub dcorr: &'a GpuTensor,
    pub doffsets: &'a GpuTensor,
    pub shape: FwShape,
    pub accumulate: bool,
}

/// Records shaders/train/pm_feature_weights_bwd.wgsl.
pub fn record_feature_weights_bwd(gpu: &Gpu, list: &mut CommandList, a: &FeatureWeightsBwd) -> Result<()> {
    let s = a.shape;
    let (hw, what) = (s.w * s.h, "record_feature_weights_bwd");
    if s.g == 0 || !s.c.is_multiple_of(s.g) {
        return Err(Error::Invalid(format!("{what}: {} channels in {} groups", s.c, s.g)));
    }
    check_len(what, "fr", a.fr, s.c * hw)?;
    check_len(what, "offsets", a.offsets, 18 * hw)?;
    check_len(what, "dcorr", a.dcorr, s.g * 9 * hw)?;
    check_len(what, "doffsets", a.doffsets, 18 * hw)?;
    let p = FeatureWeightsBwdParams {
        w: word(s.w),
        h: word(s.h),
        c: word(s.c),
        g: word(s.g),
        ed: word(s.ed),
        accumulate: a.accumulate as u32,
        pad: [0; 2],
    };
    let mut bindings = vec![uniform(gpu, &p)];
    bindings.extend([a.fr, a.offsets, a.dcorr, a.doffsets].map(|t| (&t.buffer).into()));
    list.push_kernel(
        gpu,
        KernelSpec::new(Shader::PmFeatureWeightsBwd),
        bindings,
        hw,
        (hw * 9 * s.c * 8) as u64,
    );
    Ok(())
}

fn fw_agg(s: FwShape) -> AggShape {
    AggShape {
        w: s.w,
        h: s.h,
        nh: 0,
        ed: s.ed,
        inv_dmax: 0.0,
        inv_dmin: 0.0,
        sigma: 0.0,
    }
}

/// The forward of the sampling: `corr [G, 9, HW]` of the reference features
/// sampled at the evaluation positions against the centre features.
pub fn feature_corr_t<T: Real>(fr: &[f32], offsets: &[T], s: FwShape) -> Vec<T> {
    let (hw, cg) = (s.w * s.h, s.c / s.g);
    let mut corr = vec![T::of(0.0); s.g * 9 * hw];
    for px in 0..hw {
        for k in 0..9 {
            let t = eval_sample(offsets, fw_agg(s), px, k);
            for ch in 0..s.c {
                let plane = &fr[ch * hw..(ch + 1) * hw];
                let mut v = T::of(0.0);
                (0..4).for_each(|q| v += t.wt[q] * T::of(plane[t.idx[q]]));
                corr[((ch / cg) * 9 + k) * hw + px] += v * T::of(plane[px]) / T::of(cg as f32);
            }
        }
    }
    corr
}

/// CPU twin of [`record_feature_weights_bwd`]: writes or adds to `doff [18, HW]`.
pub fn feature_weights_bwd_t<T: Real>(fr: &[f32], offsets: &[T], dcorr: &[T], s: FwShape, accumulate: bool, doff: &mut [T]) {
    let (hw, cg) = (s.w * s.h, s.c / s.g);
    for px in 0..hw {
        for k in 0..9 {
            let t = eval_sample(offsets, fw_agg(s), px, k);
            let (mut ax, mut ay) = (T::of(0.0), T::of(0.0));
            for ch in 0..s.c {
                let plane = &fr[ch * hw..(ch + 1) * hw];
                let ds = dcorr[((ch / cg) * 9 + k) * hw + px] * T::of(plane[px]) / T::of(cg as f32);
                let (gx, gy) = position_grad_t(&t, t.idx.map(|i| T::of(plane[i])));
                ax += ds * gx;
                ay += ds * gy;
            }
            let (ox, oy) = (2 * k * hw + px, (2 * k + 1) * hw + px);
            doff[ox] = if accumulate { doff[ox] + ax } else { ax };
            doff[oy] = if accumulate { doff[oy] + ay } else { ay };
        }
    }
}

// ---- pixel-wise view weight ---------------------------------------------------------------

uniform_blocks! {
    /// `struct P` of pm_view_weight_bwd.wgsl.
    ViewWeightBwdParams { hw: u32, nh: u32, pad: [u32; 2] }
}

/// The view weight's sigmoid-and-max backward for one view: the MLP's
/// logits `y [NH, HW]` and `dvw [HW]` in, `dy [NH, HW]` out.
pub struct ViewWeightBwd<'a> {
    pub y: &'a GpuTensor,
    pub dvw: &'a GpuTensor,
    pub dy: &'a GpuTensor,
    pub hw: usize,
    pub nh: usize,
}

/// Records shaders/train/pm_view_weight_bwd.wgsl.
pub fn record_view_weight_bwd(gpu: &Gpu, list: &mut CommandList, a: &ViewWeightBwd) -> Result<()> {
    let what = "record_view_weight_bwd";
    if a.nh == 0 {
        return Err(Error::Invalid(format!("{what}: no hypotheses")));
    }
    check_len(what, "y", a.y, a.nh * a.hw)?;
    check_len(what, "dvw", a.dvw, a.hw)?;
    check_len(what, "dy", a.dy, a.nh * a.hw)?;
    let p = ViewWeightBwdParams {
        hw: word(a.hw),
        nh: word(a.nh),
        pad: [0; 2],
    };
    let bindings = vec![
        uniform(gpu, &p),
        (&a.y.buffer).into(),
        (&a.dvw.buffer).into(),
        (&a.dy.buffer).into(),
    ];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmViewWeightBwd), bindings, a.hw, 0);
    Ok(())
}

uniform_blocks! {
    /// `struct P` of pm_view_corr_bwd.wgsl.
    ViewCorrBwdParams { hw: u32, nh: u32, c: u32, g: u32 }
}

/// One source view's `Sim_v` backward (the pixel-wise net's input): `dsim
/// [G, NH, HW]`, this view's warped features `wf [C, NH, HW]` and `fr [C, HW]`
/// in; added to `dwf [C, NH, HW]` and `dfr [C, HW]` (call after the view
/// aggregation's backward, which writes them).
pub struct ViewCorrBwd<'a> {
    pub dsim: &'a GpuTensor,
    pub wf: &'a GpuTensor,
    pub fr: &'a GpuTensor,
    pub dwf: &'a GpuTensor,
    pub dfr: &'a GpuTensor,
    pub shape: CorrShape,
}

/// Records shaders/train/pm_view_corr_bwd.wgsl.
pub fn record_view_corr_bwd(gpu: &Gpu, list: &mut CommandList, a: &ViewCorrBwd) -> Result<()> {
    let CorrShape { hw, nh, c, g, .. } = a.shape;
    let what = "record_view_corr_bwd";
    if g == 0 || !c.is_multiple_of(g) {
        return Err(Error::Invalid(format!("{what}: {c} channels in {g} groups")));
    }
    for (name, t, n) in [
        ("dsim", a.dsim, g * nh * hw),
        ("wf", a.wf, c * nh * hw),
        ("fr", a.fr, c * hw),
        ("dwf", a.dwf, c * nh * hw),
        ("dfr", a.dfr, c * hw),
    ] {
        check_len(what, name, t, n)?;
    }
    let p = ViewCorrBwdParams {
        hw: word(hw),
        nh: word(nh),
        c: word(c),
        g: word(g),
    };
    let mut bindings = vec![uniform(gpu, &p)];
    bindings.extend([a.dsim, a.wf, a.fr, a.dwf, a.dfr].map(|t| (&t.buffer).into()));
    list.push_kernel(gpu, KernelSpec::new(Shader::PmViewCorrBwd), bindings, hw, (c * nh * hw * 2) as u64);
    Ok(())
}

/// CPU twin of [`record_view_corr_bwd`] (the backward of [`view_corr_t`]):
/// adds to `dwf [C, NH, HW]` and `dfr [C, HW]`.
pub fn view_corr_bwd_t<T: Real>(dsim: &[T], wf: &[T], fr: &[T], s: CorrShape, dwf: &mut [T], dfr: &mut [T]) {
    let (hw, nh, cg) = (s.hw, s.nh, s.c / s.g);
    let k = T::of(cg as f32);
    for ch in 0..s.c {
        for px in 0..hw {
            let f = fr[ch * hw + px];
            let mut acc = T::of(0.0);
            for d in 0..nh {
                let (gd, i) = (dsim[((ch / cg) * nh + d) * hw + px], (ch * nh + d) * hw + px);
                acc += gd * wf[i];
                dwf[i] += gd * f / k;
            }
            dfr[ch * hw + px] += acc / k;
        }
    }
}

fn sigmoid_t<T: Real>(x: T) -> T {
    T::of(1.0) / (T::of(1.0) + (-x).exp())
}

/// (first arg-max, max) of sigmoid(y) over the hypotheses at `px`.
fn vw_max<T: Real>(y: &[T], hw: usize, nh: usize, px: usize) -> (usize, T) {
    (1..nh).fold((0, sigmoid_t(y[px])), |(b, top), d| {
        let s = sigmoid_t(y[d * hw + px]);
        if s > top { (d, s) } else { (b, top) }
    })
}

/// The forward: `VW [HW] = max_d sigmoid(y)`.
pub fn view_weight_t<T: Real>(y: &[T], hw: usize, nh: usize) -> Vec<T> {
    (0..hw).map(|px| vw_max(y, hw, nh, px).1).collect()
}

/// CPU twin of [`record_view_weight_bwd`]: `dy [NH, HW]`.
pub fn view_weight_bwd_t<T: Real>(y: &[T], dvw: &[T], hw: usize, nh: usize) -> Vec<T> {
    let mut dy = vec![T::of(0.0); nh * hw];
    for (px, &g) in dvw.iter().enumerate().take(hw) {
        let (d, s) = vw_max(y, hw, nh, px);
        dy[d * hw + px] = g * s * (T::of(1.0) - s);
    }
    dy
}

// ---- training forward of the correlations -------------------------------------------------

/// A tensor inside a buffer: its first element's offset.
#[derive(Clone, Copy)]
pub struct At<'a> {
    pub buf: &'a Arc<GpuBuffer>,
    pub off: usize,
}

impl<'a> At<'a> {
    pub fn of(t: &'a GpuTensor) -> Self {
        At { buf: &t.buffer, off: 0 }
    }

    fn check(&self, what: &str, name: &str, len: usize) -> Result<()> {
        if ((self.off + len) * 4) as u64 > self.buf.size {
            return Err(Error::Invalid(format!(
                "{what}: `{name}` needs elements {}..{} of a buffer of {}",
                self.off,
                self.off + len,
                self.buf.size / 4
            )));
        }
        Ok(())
    }
}

/// What pm_corr_train writes: the view's correlation, or the view
/// aggregation's first, middle or last (normalising) view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CorrMode {
    Sim = 0,
    First = 1,
    Add = 2,
    Last = 3,
}

uniform_blocks! {
    /// `struct P` of pm_corr_train.wgsl.
    CorrTrainParams { hw: u32, nh: u32, c: u32, g: u32, nv: u32, view: u32, mode: u32, fr_off: u32, vw_off: u32, out_off: u32, pad: [u32; 2] }
    /// `struct P` of pm_feature_corr.wgsl.
    FeatureCorrParams { w: u32, h: u32, c: u32, g: u32, ed: u32, fr_off: u32, off_off: u32, out_off: u32 }
    /// `struct P` of pm_view_weight_train.wgsl.
    ViewWeightTrainParams { hw: u32, nh: u32, view: u32, y_off: u32, vw_off: u32, pad: [u32; 3] }
}

/// One view's correlation (pm_corr_train): its warped features `wf [C, NH, HW]`,
/// the reference features `fr [C, HW]`, the view weights `vw [V, HW]` (read
/// unless `mode` is [`CorrMode::Sim`]) and `out [G, NH, HW]`.
pub struct CorrTrain<'a> {
    pub wf: &'a GpuTensor,
    pub fr: At<'a>,
    pub vw: At<'a>,
    pub out: At<'a>,
    pub view: usize,
    pub mode: CorrMode,
    pub shape: CorrShape,
}

/// Records shaders/train/pm_corr_train.wgsl (twins: [`view_corr_t`], [`aggregate_t`]).
pub fn record_corr_train(gpu: &Gpu, list: &mut CommandList, a: &CorrTrain) -> Result<()> {
    let (s, what) = (a.shape, "record_corr_train");
    if s.g == 0 || s.c % s.g != 0 || a.view >= s.nv.max(1) {
        return Err(Error::Invalid(format!(
            "{what}: {} channels in {} groups, view {} of {}",
            s.c, s.g, a.view, s.nv
        )));
    }
    check_len(what, "wf", a.wf, s.c * s.nh * s.hw)?;
    a.fr.check(what, "fr", s.c * s.hw)?;
    if a.mode != CorrMode::Sim {
        a.vw.check(what, "vw", s.nv * s.hw)?;
    }
    a.out.check(what, "out", s.g * s.nh * s.hw)?;
    let p = CorrTrainParams {
        hw: word(s.hw),
        nh: word(s.nh),
        c: word(s.c),
        g: word(s.g),
        nv: word(s.nv),
        view: word(a.view),
        mode: a.mode as u32,
        fr_off: word(a.fr.off),
        vw_off: word(a.vw.off),
        out_off: word(a.out.off),
        pad: [0; 2],
    };
    let bindings = vec![
        uniform(gpu, &p),
        (&a.wf.buffer).into(),
        a.fr.buf.into(),
        a.vw.buf.into(),
        a.out.buf.into(),
    ];
    let n = s.g * s.nh * s.hw;
    list.push_kernel(gpu, KernelSpec::new(Shader::PmCorrTrain), bindings, n, (n * (s.c / s.g)) as u64);
    Ok(())
}

/// The feature weights' input (pm_feature_corr): the reference features
/// `fr [C, HW]`, the evaluation offsets `[18, HW]`, `corr [G, 9, HW]` out.
pub struct FeatureCorr<'a> {
    pub fr: At<'a>,
    pub offsets: At<'a>,
    pub corr: At<'a>,
    pub shape: FwShape,
}

/// Records shaders/train/pm_feature_corr.wgsl (twin: [`feature_corr_t`]).
pub fn record_feature_corr(gpu: &Gpu, list: &mut CommandList, a: &FeatureCorr) -> Result<()> {
    let (s, what) = (a.shape, "record_feature_corr");
    let hw = s.w * s.h;
    if s.g == 0 || s.c % s.g != 0 || s.w < 2 || s.h < 2 {
        return Err(Error::Invalid(format!(
            "{what}: {} channels in {} groups on {}x{}",
            s.c, s.g, s.w, s.h
        )));
    }
    a.fr.check(what, "fr", s.c * hw)?;
    a.offsets.check(what, "offsets", 18 * hw)?;
    a.corr.check(what, "corr", s.g * 9 * hw)?;
    let p = FeatureCorrParams {
        w: word(s.w),
        h: word(s.h),
        c: word(s.c),
        g: word(s.g),
        ed: word(s.ed),
        fr_off: word(a.fr.off),
        off_off: word(a.offsets.off),
        out_off: word(a.corr.off),
    };
    let bindings = vec![uniform(gpu, &p), a.fr.buf.into(), a.offsets.buf.into(), a.corr.buf.into()];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmFeatureCorr), bindings, hw, (hw * 9 * s.c * 5) as u64);
    Ok(())
}

/// Records shaders/train/pm_view_weight_train.wgsl: row `view` of `vw [V, HW]`
/// = max over `nh` hypotheses of the sigmoid of the logits `y [NH, HW]`
/// (twin: [`view_weight_t`]).
pub fn record_view_weight_train(
    gpu: &Gpu,
    list: &mut CommandList,
    y: At,
    vw: At,
    (hw, nh, nv, view): (usize, usize, usize, usize),
) -> Result<()> {
    let what = "record_view_weight_train";
    if view >= nv || nh == 0 {
        return Err(Error::Invalid(format!("{what}: view {view} of {nv}, {nh} hypotheses")));
    }
    y.check(what, "y", nh * hw)?;
    vw.check(what, "vw", nv * hw)?;
    let p = ViewWeightTrainParams {
        hw: word(hw),
        nh: word(nh),
        view: word(view),
        y_off: word(y.off),
        vw_off: word(vw.off),
        pad: [0; 3],
    };
    let bindings = vec![uniform(gpu, &p), y.buf.into(), vw.buf.into()];
    list.push_kernel(gpu, KernelSpec::new(Shader::PmViewWeightTrain), bindings, hw, 0);
    Ok(())
}
