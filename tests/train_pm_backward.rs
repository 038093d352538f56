//! PatchMatch training backward (issue 19, docs/training-full.md): each
//! kernel against its CPU twin (f32), the f64 twin against central
//! differences, the f32 twin against the f64 one, and two GPU runs of the
//! same list to the bit. Small random shapes; every figure is printed with
//! its tolerance.

mod common;

use common::fdiff::{central, dot, f32s, f64s, rel64};
use common::pm_train::record_aggregate;
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::nn::patchmatch_train::*;

fn read(g: &Gpu, t: &GpuTensor) -> Vec<f32> {
    g.read(t).expect("readback")
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Runs `list` twice (its outputs must not accumulate): the outputs of the
/// first run, and whether the second gave the same bits.
fn run_twice(g: &Gpu, list: &CommandList, outs: &[&GpuTensor]) -> (Vec<Vec<f32>>, bool) {
    g.run(list).expect("run");
    let first: Vec<Vec<f32>> = outs.iter().map(|t| read(g, t)).collect();
    g.run(list).expect("run again");
    let same = outs.iter().zip(&first).all(|(t, v)| bits(&read(g, t)) == bits(v));
    (first, same)
}

// ---- depth regression --------------------------------------------------------------------

fn regress_case(inverse: bool) {
    let g = gpu();
    let s = RegressShape {
        b: 2,
        nh: if inverse { 8 } else { 11 },
        hw: 5 * 7,
    };
    let n = s.b * s.nh * s.hw;
    let mut rng = Rng::new(if inverse { 11 } else { 12 });
    let score = rng.vec(n, -2.0, 2.0);
    let hyp = rng.vec(n, 0.5, 0.8);
    let ddepth = rng.vec(s.b * s.hw, -1.0, 1.0);
    let (prob, _) = regress_t(&score, &hyp, s, inverse);
    let shape = [s.b, s.nh, s.hw];
    let (tp, th, td) = (g.upload(&shape, &prob), g.upload(&shape, &hyp), g.upload(&[s.b, s.hw], &ddepth));
    let (ds, dh) = (g.tensor(&shape), g.tensor(&shape));
    let mut list = CommandList::new();
    let a = RegressBwd {
        prob: &tp,
        hyp: &th,
        ddepth: &td,
        dscore: &ds,
        dhyp: &dh,
        shape: s,
        inverse,
    };
    record_regress_bwd(&g, &mut list, &a).expect("record");
    let (out, same) = run_twice(&g, &list, &[&ds, &dh]);
    let (gs, gh) = (&out[0], &out[1]);
    let (cs, ch) = regress_bwd_t(&prob, &hyp, &ddepth, s, inverse);
    let (rs, rh) = (max_diff(gs, &cs).1, max_diff(gh, &ch).1);

    // f64: the twin against central differences of L = sum r D
    let (score64, hyp64, r64) = (f64s(&score), f64s(&hyp), f64s(&ddepth));
    let (prob64, _) = regress_t(&score64, &hyp64, s, inverse);
    let (as64, ah64) = regress_bwd_t(&prob64, &hyp64, &r64, s, inverse);
    let fs = central(&score64, 1e-5, &|x| dot(&r64, &regress_t(x, &hyp64, s, inverse).1));
    let fh = central(&hyp64, 1e-7, &|x| dot(&r64, &regress_t(&score64, x, s, inverse).1));
    let (es, eh) = (rel64(&as64, &fs), rel64(&ah64, &fh));
    let (ts, th32) = (max_diff(&cs, &f32s(&as64)).1, max_diff(&ch, &f32s(&ah64)).1);
    let mode = if inverse { "inverse" } else { "expectation" };
    println!("regress_bwd {mode}: gpu vs cpu dscore {rs:.2e} dhyp {rh:.2e} (tol 1e-5); same bits twice: {same}");
    println!("regress_bwd {mode}: f64 vs central differences dscore {es:.2e} dhyp {eh:.2e} (tol 1e-6)");
    println!("regress_bwd {mode}: f32 vs f64 twin dscore {ts:.2e} dhyp {th32:.2e} (tol 1e-5)");
    assert!(same, "two runs differ");
    assert!(rs <= 1e-5 && rh <= 1e-5, "gpu vs cpu");
    assert!(es <= 1e-6 && eh <= 1e-6, "f64 vs central differences");
    assert!(ts <= 1e-5 && th32 <= 1e-5, "f32 vs f64");
}

#[test]
fn regress_bwd_expectation_matches_cpu_and_differences() {
    regress_case(false);
}

#[test]
fn regress_bwd_inverse_matches_cpu_and_differences() {
    regress_case(true);
}

#[test]
fn regress_bwd_refuses_mismatched_shapes() {
    let g = gpu();
    let s = RegressShape { b: 1, nh: 4, hw: 6 };
    let (t, short) = (g.tensor(&[4, 6]), g.tensor(&[5]));
    let a = RegressBwd {
        prob: &t,
        hyp: &t,
        ddepth: &short,
        dscore: &t,
        dhyp: &t,
        shape: s,
        inverse: false,
    };
    let err = record_regress_bwd(&g, &mut CommandList::new(), &a).expect_err("short ddepth accepted");
    println!("refused: {err}");
    assert!(err.to_string().contains("ddepth"));
}

// ---- correlation and view aggregation -----------------------------------------------------

struct CorrCase {
    s: CorrShape,
    wf: Vec<Vec<f32>>,
    fr: Vec<f32>,
    vw: Vec<f32>,
    dagg: Vec<f32>,
}

fn corr_case() -> CorrCase {
    let s = CorrShape {
        hw: 6 * 5,
        nh: 5,
        c: 8,
        g: 4,
        nv: 3,
    };
    let mut rng = Rng::new(21);
    CorrCase {
        wf: (0..s.nv).map(|_| rng.vec(s.c * s.nh * s.hw, -1.0, 1.0)).collect(),
        fr: rng.vec(s.c * s.hw, -1.0, 1.0),
        vw: rng.vec(s.nv * s.hw, 0.05, 1.0),
        dagg: rng.vec(s.g * s.nh * s.hw, -1.0, 1.0),
        s,
    }
}

/// GPU: (dwf per view, dfr, dvw).
fn corr_gpu(g: &Gpu, k: &CorrCase, agg: &[f32]) -> (Vec<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let s = k.s;
    let up = |v: &[f32]| g.upload(&[v.len()], v);
    let (dagg, tagg, vw, fr) = (up(&k.dagg), up(agg), up(&k.vw), up(&k.fr));
    let wf: Vec<GpuTensor> = k.wf.iter().map(|w| up(w)).collect();
    let dwf: Vec<GpuTensor> = (0..s.nv).map(|_| g.tensor(&[s.c * s.nh * s.hw])).collect();
    let (dfr, dvw) = (g.tensor(&[s.c * s.hw]), g.tensor(&[s.nv * s.hw]));
    let mut list = CommandList::new();
    for v in 0..s.nv {
        let a = CorrelationBwd {
            dagg: &dagg,
            agg: &tagg,
            vw: &vw,
            wf: &wf[v],
            fr: &fr,
            dwf: &dwf[v],
            dfr: &dfr,
            dvw: &dvw,
            shape: s,
            view: v,
            first: v == 0,
            want_vw: true,
        };
        record_correlation_bwd(g, &mut list, &a).expect("record");
    }
    g.run(&list).expect("run");
    (dwf.iter().map(|t| read(g, t)).collect(), read(g, &dfr), read(g, &dvw))
}

/// CPU twin in any precision: (dwf per view, dfr, dvw).
fn corr_cpu<T: ddlmvs::nn::mixture::Real>(s: CorrShape, wf: &[Vec<T>], fr: &[T], vw: &[T], dagg: &[T]) -> (Vec<Vec<T>>, Vec<T>, Vec<T>) {
    let agg = aggregate_t(wf, fr, vw, s);
    let mut dfr = vec![T::of(0.0); s.c * s.hw];
    let (mut dwf, mut dvw) = (Vec::new(), Vec::new());
    for (v, w) in wf.iter().enumerate() {
        let h = CorrelationHost {
            dagg,
            agg: &agg,
            vw,
            wf: w,
            fr,
        };
        let (w, r) = correlation_bwd_t(&h, s, v, v == 0, &mut dfr);
        dwf.push(w);
        dvw.extend(r);
    }
    (dwf, dfr, dvw)
}

#[test]
fn correlation_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let k = corr_case();
    let s = k.s;
    let agg = aggregate_t(&k.wf, &k.fr, &k.vw, s);
    let (gw, gf, gv) = corr_gpu(&g, &k, &agg);
    let (gw2, gf2, gv2) = corr_gpu(&g, &k, &agg);
    let same = gw.concat() == gw2.concat() && bits(&gf) == bits(&gf2) && bits(&gv) == bits(&gv2);
    let (cw, cf, cv) = corr_cpu(s, &k.wf, &k.fr, &k.vw, &k.dagg);
    let rw = max_diff(&gw.concat(), &cw.concat()).1;
    let (rf, rv) = (max_diff(&gf, &cf).1, max_diff(&gv, &cv).1);

    let wf64: Vec<Vec<f64>> = k.wf.iter().map(|w| f64s(w)).collect();
    let (fr64, vw64, r64) = (f64s(&k.fr), f64s(&k.vw), f64s(&k.dagg));
    let (aw, af, av) = corr_cpu(s, &wf64, &fr64, &vw64, &r64);
    let loss = |wf: &[Vec<f64>], fr: &[f64], vw: &[f64]| dot(&r64, &aggregate_t(wf, fr, vw, s));
    let n = s.c * s.nh * s.hw;
    let fw = central(&wf64.concat(), 1e-6, &|x| {
        let views: Vec<Vec<f64>> = x.chunks(n).map(|c| c.to_vec()).collect();
        loss(&views, &fr64, &vw64)
    });
    let ff = central(&fr64, 1e-6, &|x| loss(&wf64, x, &vw64));
    let fv = central(&vw64, 1e-6, &|x| loss(&wf64, &fr64, x));
    let (ew, ef, ev) = (rel64(&aw.concat(), &fw), rel64(&af, &ff), rel64(&av, &fv));
    let tw = max_diff(&cw.concat(), &f32s(&aw.concat())).1;
    let (tf, tv) = (max_diff(&cf, &f32s(&af)).1, max_diff(&cv, &f32s(&av)).1);
    println!("correlation_bwd: gpu vs cpu dwf {rw:.2e} dfr {rf:.2e} dvw {rv:.2e} (tol 1e-5); same bits twice: {same}");
    println!("correlation_bwd: f64 vs central differences dwf {ew:.2e} dfr {ef:.2e} dvw {ev:.2e} (tol 1e-6)");
    println!("correlation_bwd: f32 vs f64 twin dwf {tw:.2e} dfr {tf:.2e} dvw {tv:.2e} (tol 1e-5)");
    assert!(same, "two runs differ");
    assert!(rw <= 1e-5 && rf <= 1e-5 && rv <= 1e-5, "gpu vs cpu");
    assert!(ew <= 1e-6 && ef <= 1e-6 && ev <= 1e-6, "f64 vs central differences");
    assert!(tw <= 1e-5 && tf <= 1e-5 && tv <= 1e-5, "f32 vs f64");
}

/// The per-view correlation's backward (stage 3's pixel-wise net input) adds to the
/// gradients the view aggregation wrote: random starting values stand for them.
#[test]
fn view_corr_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let s = CorrShape {
        hw: 7 * 5,
        nh: 6,
        c: 8,
        g: 4,
        nv: 2,
    };
    let mut rng = Rng::new(81);
    let (nw, nf) = (s.c * s.nh * s.hw, s.c * s.hw);
    let (dsim, wf, fr) = (
        rng.vec(s.g * s.nh * s.hw, -1.0, 1.0),
        rng.vec(nw, -1.0, 1.0),
        rng.vec(nf, -1.0, 1.0),
    );
    let (base_w, base_f) = (rng.vec(nw, -1.0, 1.0), rng.vec(nf, -1.0, 1.0));
    let run = || {
        let up = |v: &[f32]| g.upload(&[v.len()], v);
        let (td, tw, tf, tdw, tdf) = (up(&dsim), up(&wf), up(&fr), up(&base_w), up(&base_f));
        let a = ViewCorrBwd {
            dsim: &td,
            wf: &tw,
            fr: &tf,
            dwf: &tdw,
            dfr: &tdf,
            shape: s,
        };
        let mut list = CommandList::new();
        record_view_corr_bwd(&g, &mut list, &a).expect("record");
        g.run(&list).expect("run");
        (read(&g, &tdw), read(&g, &tdf))
    };
    let ((gw, gf), (gw2, gf2)) = (run(), run());
    let same = bits(&gw) == bits(&gw2) && bits(&gf) == bits(&gf2);
    let (mut cw, mut cf) = (base_w.clone(), base_f.clone());
    view_corr_bwd_t(&dsim, &wf, &fr, s, &mut cw, &mut cf);
    let (rw, rf) = (max_diff(&gw, &cw).1, max_diff(&gf, &cf).1);
    let (d64, w64, f64_) = (f64s(&dsim), f64s(&wf), f64s(&fr));
    let (mut aw, mut af) = (vec![0f64; nw], vec![0f64; nf]);
    view_corr_bwd_t(&d64, &w64, &f64_, s, &mut aw, &mut af);
    let fw = central(&w64, 1e-6, &|x| dot(&d64, &view_corr_t(x, &f64_, s)));
    let ff = central(&f64_, 1e-6, &|x| dot(&d64, &view_corr_t(&w64, x, s)));
    let (ew, ef) = (rel64(&aw, &fw), rel64(&af, &ff));
    let (mut zw, mut zf) = (vec![0f32; nw], vec![0f32; nf]);
    view_corr_bwd_t(&dsim, &wf, &fr, s, &mut zw, &mut zf);
    let (tw, tf) = (max_diff(&zw, &f32s(&aw)).1, max_diff(&zf, &f32s(&af)).1);
    println!("view_corr_bwd: gpu vs cpu dwf {rw:.2e} dfr {rf:.2e} (tol 1e-6); same bits twice: {same}");
    println!("view_corr_bwd: f64 vs central differences dwf {ew:.2e} dfr {ef:.2e} (tol 1e-6)");
    println!("view_corr_bwd: f32 vs f64 twin dwf {tw:.2e} dfr {tf:.2e} (tol 1e-5)");
    assert!(same, "two runs differ");
    assert!(rw <= 1e-6 && rf <= 1e-6, "gpu vs cpu");
    assert!(ew <= 1e-6 && ef <= 1e-6, "f64 vs central differences");
    assert!(tw <= 1e-5 && tf <= 1e-5, "f32 vs f64");
}

// ---- warping ------------------------------------------------------------------------------

/// A warped sample's tolerance: its projected coordinate (up to ~10 px here) carries about one
/// ulp (~1e-6) of rounding that differs between drivers that fuse multiply-adds and those that
/// do not, and a bilinear sample of values in [-1, 1] moves by up to twice that per ulp (seen:
/// 1.9e-7 on lavapipe, 1.7e-6 on llvmpipe through wgpu's OpenGL backend).
const WARP_FWD_TOL: f32 = 5e-6;

struct WarpCase {
    rows: [[f32; 4]; 3],
    s: WarpShape,
    src: Vec<f32>,
    hyp: Vec<f32>,
    dwf: Vec<f32>,
}

/// A near-identity warp shifted so that part of the samples fall off the
/// image, with 5 % of the hypotheses negative (invalid projections).
fn warp_case() -> WarpCase {
    let s = WarpShape { w: 9, h: 7, nh: 6, c: 5 };
    let hw = s.w * s.h;
    let mut rng = Rng::new(31);
    let rows = [[1.02, 0.03, -0.4, 1.3], [-0.02, 0.97, 0.3, -0.9], [0.004, -0.003, 1.0, 0.02]];
    let hyp = (0..s.nh * hw)
        .map(|_| if rng.next_f32() < 0.05 { -0.2 } else { rng.range(0.5, 0.8) })
        .collect();
    WarpCase {
        rows,
        s,
        src: rng.vec(s.c * hw, -1.0, 1.0),
        hyp,
        dwf: rng.vec(s.c * s.nh * hw, -1.0, 1.0),
    }
}

/// GPU: (wf, dsrc written, dsrc accumulated onto `base`).
fn warp_gpu(g: &Gpu, k: &WarpCase, base: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let s = k.s;
    let (src, hyp, dwf) = (
        g.upload(&[k.src.len()], &k.src),
        g.upload(&[k.hyp.len()], &k.hyp),
        g.upload(&[k.dwf.len()], &k.dwf),
    );
    let wf = g.tensor(&[k.dwf.len()]);
    let (dsrc, dacc) = (g.tensor(&[k.src.len()]), g.upload(&[base.len()], base));
    let mut list = CommandList::new();
    let fwd = WarpTrain {
        rows: k.rows,
        src: &src,
        hyp: &hyp,
        shape: s,
    };
    record_warp_train(g, &mut list, &fwd, &wf).expect("record forward");
    for (out, accumulate) in [(&dsrc, false), (&dacc, true)] {
        let a = WarpBwd {
            rows: k.rows,
            hyp: &hyp,
            dwf: &dwf,
            dsrc: out,
            shape: s,
            accumulate,
        };
        record_warp_bwd(g, &mut list, &a).expect("record backward");
    }
    g.run(&list).expect("run");
    (read(g, &wf), read(g, &dsrc), read(g, &dacc))
}

#[test]
fn warp_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let k = warp_case();
    let s = k.s;
    let base = Rng::new(32).vec(k.src.len(), -1.0, 1.0);
    let (gw, gd, ga) = warp_gpu(&g, &k, &base);
    let (_, gd2, ga2) = warp_gpu(&g, &k, &base);
    let same = bits(&gd) == bits(&gd2) && bits(&ga) == bits(&ga2);
    let cw = warp_train_t(&k.rows, &k.src, &k.hyp, s);
    let mut cd = vec![0f32; k.src.len()];
    warp_bwd_t(&k.rows, &k.dwf, &k.hyp, s, false, &mut cd);
    let mut ca = base.clone();
    warp_bwd_t(&k.rows, &k.dwf, &k.hyp, s, true, &mut ca);
    let (rw, rd, ra) = (max_diff(&gw, &cw).1, max_diff(&gd, &cd).1, max_diff(&ga, &ca).1);
    let exact = bits(&gd) == bits(&cd);

    let (src64, r64) = (f64s(&k.src), f64s(&k.dwf));
    let mut ad = vec![0f64; k.src.len()];
    warp_bwd_t(&k.rows, &r64, &k.hyp, s, false, &mut ad);
    let fd = central(&src64, 1e-3, &|x| dot(&r64, &warp_train_t(&k.rows, x, &k.hyp, s)));
    let ed = rel64(&ad, &fd);
    let td = max_diff(&cd, &f32s(&ad)).1;
    let hw = s.w * s.h;
    let used = (0..s.nh * hw)
        .flat_map(|id| warp_taps(&k.rows, id % hw, k.hyp[id], s.w, s.h).wt)
        .filter(|&w| w != 0.0)
        .count();
    let untouched = ad.iter().filter(|&&v| v == 0.0).count();
    println!(
        "warp: {} hypothesis samples, {used} of {} taps inside the image, {untouched} of {} source values without gradient",
        s.nh * hw,
        4 * s.nh * hw,
        ad.len()
    );
    println!("warp forward: gpu vs cpu {rw:.2e} (tol {WARP_FWD_TOL:.0e})");
    println!(
        "warp_bwd: gpu vs cpu written {rd:.2e} accumulated {ra:.2e} (tol 1e-6; same bits as the cpu scatter: {exact}); same bits twice: {same}"
    );
    println!("warp_bwd: f64 vs central differences {ed:.2e} (tol 1e-9, the warp is linear); f32 vs f64 twin {td:.2e} (tol 1e-5)");
    assert!(
        used > 4 * s.nh * hw / 2 && used < 4 * s.nh * hw,
        "the case should have taps inside and outside"
    );
    assert!(same, "two runs differ");
    assert!(rw <= WARP_FWD_TOL && rd <= 1e-6 && ra <= 1e-6, "gpu vs cpu");
    assert!(ed <= 1e-9, "f64 vs central differences");
    assert!(td <= 1e-5, "f32 vs f64");
}

// ---- adaptive spatial aggregation ---------------------------------------------------------

struct AggCase {
    s: AggShape,
    hyp: Vec<f32>,
    cost: Vec<f32>,
    fw: Vec<f32>,
    offsets: Vec<f32>,
    dscore: Vec<f32>,
}

/// Offsets up to 1.5 pixels, so that border pixels' samples are clamped.
fn agg_case() -> AggCase {
    let s = AggShape {
        w: 8,
        h: 6,
        nh: 5,
        ed: 1,
        inv_dmax: 1.0 / 0.8,
        inv_dmin: 1.0 / 0.5,
        sigma: 0.025,
    };
    let hw = s.w * s.h;
    let mut rng = Rng::new(41);
    AggCase {
        hyp: rng.vec(s.nh * hw, 0.55, 0.75),
        cost: rng.vec(s.nh * hw, -2.0, 2.0),
        fw: rng.vec(9 * hw, 0.2, 1.0),
        offsets: rng.vec(18 * hw, -1.5, 1.5),
        dscore: rng.vec(s.nh * hw, -1.0, 1.0),
        s,
    }
}

/// GPU: (dcost, dfw, doffsets).
fn agg_gpu(g: &Gpu, k: &AggCase) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let up = |v: &[f32]| g.upload(&[v.len()], v);
    let (hyp, cost, fw, off, dscore) = (up(&k.hyp), up(&k.cost), up(&k.fw), up(&k.offsets), up(&k.dscore));
    let mut list = CommandList::new();
    let [dcost, dfw, doff] = record_aggregate(g, &mut list, [&hyp, &cost, &fw, &off, &dscore], k.s);
    g.run(&list).expect("run");
    (read(g, &dcost), read(g, &dfw), read(g, &doff))
}

#[test]
fn aggregate_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let k = agg_case();
    let s = k.s;
    let (gc, gf, go) = agg_gpu(&g, &k);
    let (gc2, gf2, go2) = agg_gpu(&g, &k);
    let same = bits(&gc) == bits(&gc2) && bits(&gf) == bits(&gf2) && bits(&go) == bits(&go2);
    let dw = depth_weights_cpu(&k.hyp, &k.offsets, s);
    let c = aggregate_bwd_t(&k.cost, &k.fw, &k.offsets, &dw, &k.dscore, s);
    let (rc, rf, ro) = (max_diff(&gc, &c.dcost).1, max_diff(&gf, &c.dfw).1, max_diff(&go, &c.doffsets).1);

    let (cost64, fw64, off64, r64) = (f64s(&k.cost), f64s(&k.fw), f64s(&k.offsets), f64s(&k.dscore));
    let a = aggregate_bwd_t(&cost64, &fw64, &off64, &dw, &r64, s);
    let loss = |c: &[f64], f: &[f64], o: &[f64]| dot(&r64, &aggregate_score_t(c, f, o, &dw, s));
    let fc = central(&cost64, 1e-6, &|x| loss(x, &fw64, &off64));
    let ff = central(&fw64, 1e-6, &|x| loss(&cost64, x, &off64));
    let fo = central(&off64, 1e-7, &|x| loss(&cost64, &fw64, x));
    let (ec, ef, eo) = (rel64(&a.dcost, &fc), rel64(&a.dfw, &ff), rel64(&a.doffsets, &fo));
    let (tc, tf) = (max_diff(&c.dcost, &f32s(&a.dcost)).1, max_diff(&c.dfw, &f32s(&a.dfw)).1);
    let to = max_diff(&c.doffsets, &f32s(&a.doffsets)).1;
    let clamped = a.doffsets.iter().filter(|&&v| v == 0.0).count();
    println!(
        "aggregate_bwd: {clamped} of {} offset gradients are 0 (clamped at the border)",
        a.doffsets.len()
    );
    println!("aggregate_bwd: gpu vs cpu dcost {rc:.2e} dfw {rf:.2e} doffsets {ro:.2e} (tol 5e-6); same bits twice: {same}");
    println!("aggregate_bwd: f64 vs central differences dcost {ec:.2e} dfw {ef:.2e} doffsets {eo:.2e} (tol 1e-6)");
    println!("aggregate_bwd: f32 vs f64 twin dcost {tc:.2e} dfw {tf:.2e} doffsets {to:.2e} (tol 1e-5)");
    assert!(
        clamped > 0 && clamped < a.doffsets.len() / 2,
        "the case should clamp some samples, not most"
    );
    assert!(same, "two runs differ");
    assert!(rc <= 5e-6 && rf <= 5e-6 && ro <= 5e-6, "gpu vs cpu");
    assert!(ec <= 1e-6 && ef <= 1e-6 && eo <= 1e-6, "f64 vs central differences");
    assert!(tc <= 1e-5 && tf <= 1e-5 && to <= 1e-5, "f32 vs f64");
}

// ---- adaptive propagation -----------------------------------------------------------------

#[test]
fn propagation_bwd_matches_cpu_and_differences() {
    use ddlmvs::nn::patchmatch_ops::{PmParams, PmShape, hypotheses_cpu};
    let g = gpu();
    let s = PropShape {
        w: 9,
        h: 7,
        ns: 16,
        np: 16,
        pd: 1,
    };
    let hw = s.w * s.h;
    let mut rng = Rng::new(51);
    let prm = PmParams::new(0.5, 0.8, 0.025, None, 0);
    let shape = PmShape {
        h: s.h,
        w: s.w,
        c: 4,
        g: 1,
    };
    let prev = rng.vec(hw, 0.55, 0.75);
    let pre = hypotheses_cpu(&prm, Some(&prev), &[], shape, s.ns, 0, s.pd);
    let offsets = rng.vec(2 * s.np * hw, -1.5, 1.5);
    let dhyp = rng.vec((s.ns + s.np) * hw, -1.0, 1.0);
    let inference = hypotheses_cpu(&prm, Some(&prev), &offsets, shape, s.ns, s.np, s.pd);
    let fwd = max_diff(&propagate_t(&pre, &offsets, s), &inference).1;

    let up = |v: &[f32]| g.upload(&[v.len()], v);
    let (tpre, toff, tdh, tdo) = (up(&pre), up(&offsets), up(&dhyp), g.tensor(&[offsets.len()]));
    let a = PropagationBwd {
        pre: &tpre,
        offsets: &toff,
        dhyp: &tdh,
        doffsets: &tdo,
        shape: s,
    };
    let mut list = CommandList::new();
    record_propagation_bwd(&g, &mut list, &a).expect("record");
    let (out, same) = run_twice(&g, &list, &[&tdo]);
    let got = &out[0];
    let cpu = propagation_bwd_t(&pre, &offsets, &dhyp, s);
    let r = max_diff(got, &cpu).1;

    let (off64, r64) = (f64s(&offsets), f64s(&dhyp));
    let an = propagation_bwd_t(&pre, &off64, &r64, s);
    let fd = central(&off64, 1e-7, &|x| dot(&r64, &propagate_t(&pre, x, s)));
    let (e, t) = (rel64(&an, &fd), max_diff(&cpu, &f32s(&an)).1);
    println!("propagation: training forward vs the inference twin (hypotheses_cpu) {fwd:.2e} (tol 0)");
    println!("propagation_bwd: gpu vs cpu {r:.2e} (tol 5e-6); same bits twice: {same}");
    println!("propagation_bwd: f64 vs central differences {e:.2e} (tol 1e-6); f32 vs f64 twin {t:.2e} (tol 1e-5)");
    assert!(fwd == 0.0, "training forward differs from the inference twin");
    assert!(same, "two runs differ");
    assert!(r <= 5e-6, "gpu vs cpu");
    assert!(e <= 1e-6, "f64 vs central differences");
    assert!(t <= 1e-5, "f32 vs f64");
}

#[test]
fn propagation_bwd_refuses_too_many_hypotheses() {
    let g = gpu();
    let s = PropShape {
        w: 4,
        h: 4,
        ns: 32,
        np: 8,
        pd: 1,
    };
    let t = g.tensor(&[1]);
    let a = PropagationBwd {
        pre: &t,
        offsets: &t,
        dhyp: &t,
        doffsets: &t,
        shape: s,
    };
    let err = record_propagation_bwd(&g, &mut CommandList::new(), &a).expect_err("40 hypotheses accepted");
    println!("refused: {err}");
    assert!(err.to_string().contains("at most 32"));
}

// ---- feature weights ----------------------------------------------------------------------

#[test]
fn feature_weights_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let s = FwShape {
        w: 8,
        h: 6,
        c: 8,
        g: 4,
        ed: 1,
    };
    let hw = s.w * s.h;
    let mut rng = Rng::new(61);
    let fr = rng.vec(s.c * hw, -1.0, 1.0);
    let offsets = rng.vec(18 * hw, -1.5, 1.5);
    let dcorr = rng.vec(s.g * 9 * hw, -1.0, 1.0);
    let base = rng.vec(18 * hw, -1.0, 1.0);
    let up = |v: &[f32]| g.upload(&[v.len()], v);
    let (tfr, toff, tdc) = (up(&fr), up(&offsets), up(&dcorr));
    let (tw, ta) = (g.tensor(&[18 * hw]), up(&base));
    let mut list = CommandList::new();
    for (out, accumulate) in [(&tw, false), (&ta, true)] {
        let a = FeatureWeightsBwd {
            fr: &tfr,
            offsets: &toff,
            dcorr: &tdc,
            doffsets: out,
            shape: s,
            accumulate,
        };
        record_feature_weights_bwd(&g, &mut list, &a).expect("record");
    }
    g.run(&list).expect("run");
    let (gw, ga) = (read(&g, &tw), read(&g, &ta));
    let mut cw = vec![0f32; 18 * hw];
    feature_weights_bwd_t(&fr, &offsets, &dcorr, s, false, &mut cw);
    let mut ca = base.clone();
    feature_weights_bwd_t(&fr, &offsets, &dcorr, s, true, &mut ca);
    let (rw, ra) = (max_diff(&gw, &cw).1, max_diff(&ga, &ca).1);
    let ta2 = up(&base);
    let mut list2 = CommandList::new();
    let a = FeatureWeightsBwd {
        fr: &tfr,
        offsets: &toff,
        dcorr: &tdc,
        doffsets: &ta2,
        shape: s,
        accumulate: true,
    };
    record_feature_weights_bwd(&g, &mut list2, &a).expect("record");
    g.run(&list2).expect("run");
    let same = bits(&ga) == bits(&read(&g, &ta2));

    let (off64, r64) = (f64s(&offsets), f64s(&dcorr));
    let mut an = vec![0f64; 18 * hw];
    feature_weights_bwd_t(&fr, &off64, &r64, s, false, &mut an);
    let fd = central(&off64, 1e-7, &|x| dot(&r64, &feature_corr_t(&fr, x, s)));
    let (e, t) = (rel64(&an, &fd), max_diff(&cw, &f32s(&an)).1);
    println!("feature_weights_bwd: gpu vs cpu written {rw:.2e} accumulated {ra:.2e} (tol 5e-6); same bits twice: {same}");
    println!("feature_weights_bwd: f64 vs central differences {e:.2e} (tol 1e-6); f32 vs f64 twin {t:.2e} (tol 1e-5)");
    assert!(same, "two runs differ");
    assert!(rw <= 5e-6 && ra <= 5e-6, "gpu vs cpu");
    assert!(e <= 1e-6, "f64 vs central differences");
    assert!(t <= 1e-5, "f32 vs f64");
}

// ---- pixel-wise view weight ---------------------------------------------------------------

#[test]
fn view_weight_bwd_matches_cpu_and_differences() {
    let g = gpu();
    let (hw, nh) = (7 * 6, 12);
    let mut rng = Rng::new(71);
    let y = rng.vec(nh * hw, -3.0, 3.0);
    let dvw = rng.vec(hw, -1.0, 1.0);
    let (ty, tv, td) = (g.upload(&[nh, hw], &y), g.upload(&[hw], &dvw), g.tensor(&[nh, hw]));
    let a = ViewWeightBwd {
        y: &ty,
        dvw: &tv,
        dy: &td,
        hw,
        nh,
    };
    let mut list = CommandList::new();
    record_view_weight_bwd(&g, &mut list, &a).expect("record");
    let (out, same) = run_twice(&g, &list, &[&td]);
    let got = &out[0];
    let cpu = view_weight_bwd_t(&y, &dvw, hw, nh);
    let r = max_diff(got, &cpu).1;
    let routed = got.iter().filter(|&&v| v != 0.0).count();
    let (y64, r64) = (f64s(&y), f64s(&dvw));
    let an = view_weight_bwd_t(&y64, &r64, hw, nh);
    let fd = central(&y64, 1e-6, &|x| dot(&r64, &view_weight_t(x, hw, nh)));
    let (e, t) = (rel64(&an, &fd), max_diff(&cpu, &f32s(&an)).1);
    println!("view_weight_bwd: {routed} of {} logits get a gradient (one per pixel)", nh * hw);
    println!("view_weight_bwd: gpu vs cpu {r:.2e} (tol 1e-6); same bits twice: {same}");
    println!("view_weight_bwd: f64 vs central differences {e:.2e} (tol 1e-6); f32 vs f64 twin {t:.2e} (tol 1e-5)");
    assert_eq!(routed, hw, "exactly the arg-max of each pixel");
    assert!(same, "two runs differ");
    assert!(r <= 1e-6, "gpu vs cpu");
    assert!(e <= 1e-6, "f64 vs central differences");
    assert!(t <= 1e-5, "f32 vs f64");
}

// ---- FeatureNet's bilinear x2 upsampling --------------------------------------------------

#[test]
fn upsample2_bwd_matches_cpu_and_differences() {
    use ddlmvs::nn::resize::*;
    let g = gpu();
    let (planes, h, w) = (3, 5, 7);
    let n = planes * h * w;
    let mut rng = Rng::new(81);
    let x = rng.vec(n, -1.0, 1.0);
    let dout = rng.vec(4 * n, -1.0, 1.0);
    let base = rng.vec(n, -1.0, 1.0);
    let fwd = max_diff(
        &upsample2_t(&x, planes, h, w),
        &cpu_resize(&x, planes, (h, w), (2 * h, 2 * w), Filter::Bilinear),
    )
    .1;
    let (td, tw, ta) = (g.upload(&[4 * n], &dout), g.tensor(&[n]), g.upload(&[n], &base));
    let mut list = CommandList::new();
    for (din, accumulate) in [(&tw, false), (&ta, true)] {
        let a = Upsample2Bwd {
            dout: &td,
            din,
            planes,
            h,
            w,
            accumulate,
        };
        record_upsample2_bwd(&g, &mut list, &a).expect("record");
    }
    g.run(&list).expect("run");
    let (gw, ga) = (read(&g, &tw), read(&g, &ta));
    let mut cw = vec![0f32; n];
    upsample2_bwd_t(&dout, planes, (h, w), false, &mut cw);
    let mut ca = base.clone();
    upsample2_bwd_t(&dout, planes, (h, w), true, &mut ca);
    let (rw, ra) = (max_diff(&gw, &cw).1, max_diff(&ga, &ca).1);
    let tw2 = g.tensor(&[n]);
    let mut list2 = CommandList::new();
    let a = Upsample2Bwd {
        dout: &td,
        din: &tw2,
        planes,
        h,
        w,
        accumulate: false,
    };
    record_upsample2_bwd(&g, &mut list2, &a).expect("record");
    g.run(&list2).expect("run");
    let same = bits(&gw) == bits(&read(&g, &tw2));
    let r64 = f64s(&dout);
    let mut an = vec![0f64; n];
    upsample2_bwd_t(&r64, planes, (h, w), false, &mut an);
    let fd = central(&f64s(&x), 1e-3, &|v| dot(&r64, &upsample2_t(v, planes, h, w)));
    let (e, t) = (rel64(&an, &fd), max_diff(&cw, &f32s(&an)).1);
    println!("upsample2: generic forward vs cpu_resize {fwd:.2e} (tol 0)");
    println!("upsample2_bwd: gpu vs cpu written {rw:.2e} accumulated {ra:.2e} (tol 1e-6); same bits twice: {same}");
    println!("upsample2_bwd: f64 vs central differences {e:.2e} (tol 1e-9, linear); f32 vs f64 twin {t:.2e} (tol 1e-6)");
    assert!(fwd == 0.0, "generic forward differs from cpu_resize");
    assert!(same, "two runs differ");
    assert!(rw <= 1e-6 && ra <= 1e-6, "gpu vs cpu");
    assert!(e <= 1e-9, "f64 vs central differences");
    assert!(t <= 1e-6, "f32 vs f64");
}

/// Every sample of the view lands on the same four texels (a warp with no
/// rotation part), so the atomic placement of the tap sort is as contended as
/// it gets; the groups are still sorted by entry, the result the CPU scatter's.
#[test]
fn warp_bwd_is_deterministic_under_contention() {
    let g = gpu();
    let mut k = warp_case();
    k.rows = [[0.0, 0.0, 0.0, 3.3], [0.0, 0.0, 0.0, 2.6], [0.0, 0.0, 0.0, 1.0]];
    let base = vec![0f32; k.src.len()];
    let (_, gd, _) = warp_gpu(&g, &k, &base);
    let (_, gd2, _) = warp_gpu(&g, &k, &base);
    let mut cd = vec![0f32; k.src.len()];
    warp_bwd_t(&k.rows, &k.dwf, &k.hyp, k.s, false, &mut cd);
    let r = max_diff(&gd, &cd).1;
    let hw = k.s.w * k.s.h;
    let hit = (0..hw).filter(|&i| cd[i] != 0.0).count();
    println!(
        "warp_bwd under contention: {hit} texels receive all {} taps; gpu vs cpu {r:.2e} (tol 1e-6); same bits twice: {}",
        4 * k.s.nh * hw,
        bits(&gd) == bits(&gd2)
    );
    assert_eq!(hit, 4, "the case should hit exactly four texels");
    assert!(bits(&gd) == bits(&gd2), "two runs differ");
    assert!(r <= 1e-6, "gpu vs cpu");
}

/// The training forward (warped volume, then the correlation) against the
/// inference twin of the fused kernel (correlations_cpu, [H, W, C] features).
#[test]
fn warp_train_and_correlation_match_the_inference_twin() {
    use ddlmvs::nn::patchmatch_ops::{PmShape, correlations_cpu};
    let g = gpu();
    let k = warp_case();
    let (s, hw) = (k.s, k.s.w * k.s.h);
    let groups = 1;
    let fr = Rng::new(33).vec(s.c * hw, -1.0, 1.0);
    let (src, hyp) = (g.upload(&[k.src.len()], &k.src), g.upload(&[k.hyp.len()], &k.hyp));
    let wf = g.tensor(&[s.c * s.nh * hw]);
    let mut list = CommandList::new();
    let fwd = WarpTrain {
        rows: k.rows,
        src: &src,
        hyp: &hyp,
        shape: s,
    };
    record_warp_train(&g, &mut list, &fwd, &wf).expect("record");
    g.run(&list).expect("run");
    let wf = read(&g, &wf);
    let sim: Vec<f32> = (0..s.nh * hw)
        .map(|i| (0..s.c).map(|c| wf[c * s.nh * hw + i] * fr[c * hw + i % hw]).sum::<f32>() / s.c as f32)
        .collect();
    let hwc = |v: &[f32]| (0..hw * s.c).map(|i| v[(i % s.c) * hw + i / s.c]).collect::<Vec<f32>>();
    let shape = PmShape {
        h: s.h,
        w: s.w,
        c: s.c,
        g: groups,
    };
    let want = correlations_cpu(&k.rows, &hwc(&fr), &hwc(&k.src), &k.hyp, shape);
    let r = max_diff(&sim, &want).1;
    println!("training warp + correlation vs the inference twin: {r:.2e} (tol {WARP_FWD_TOL:.0e})");
    assert!(r <= WARP_FWD_TOL);
}

// ---- the offset convolutions (dilated 3x3) ------------------------------------------------

struct DilatedData {
    x: Vec<f32>,
    weight: Vec<f32>,
    bias: Vec<f32>,
    dy: Vec<f32>,
    base: Vec<f32>,
}

/// GPU results of one dilated case: y, dx, dx accumulated onto `base`, the
/// whole gradient buffer (weight at `DW_OFF`, bias at [`dilated_bias_off`],
/// every other slot 7), and whether a second run gave the same bits.
struct DilatedGot {
    y: Vec<f32>,
    dx: Vec<f32>,
    acc: Vec<f32>,
    grads: Vec<f32>,
    same: bool,
}

const DW_OFF: usize = 5;

fn dilated_bias_off(d: &DilatedData) -> usize {
    DW_OFF + d.weight.len() + 3
}

fn dilated_gpu(g: &Gpu, conv: &ddlmvs::nn::conv_dilated::DilatedConv, d: &DilatedData) -> DilatedGot {
    use ddlmvs::nn::conv_dilated::DilatedWeights;
    use ddlmvs::nn::fmap::ParamSlice;
    let (nw, boff) = (d.weight.len(), dilated_bias_off(d));
    let mut flat = vec![0f32; boff + d.bias.len()];
    flat[DW_OFF..DW_OFF + nw].copy_from_slice(&d.weight);
    flat[boff..].copy_from_slice(&d.bias);
    let pbuf = g.upload(&[flat.len()], &flat).buffer;
    let gbuf = g.upload(&[flat.len()], &vec![7.0; flat.len()]).buffer;
    let slice = |buf: &std::sync::Arc<ddlmvs::gpu::GpuBuffer>, offset, len| ParamSlice {
        buf: buf.clone(),
        offset,
        len,
    };
    let (pw, pb) = (slice(&pbuf, DW_OFF, nw), slice(&pbuf, boff, d.bias.len()));
    let (gw, gb) = (slice(&gbuf, DW_OFF, nw), slice(&gbuf, boff, d.bias.len()));
    let has_bias = conv.geom.bias;
    let (tx, tdy) = (g.upload(&[d.x.len()], &d.x), g.upload(&[d.dy.len()], &d.dy));
    let (ty, tdx, tacc) = (g.tensor(&[d.dy.len()]), g.tensor(&[d.x.len()]), g.upload(&[d.x.len()], &d.base));
    let wts = DilatedWeights {
        weight: &pw,
        bias: has_bias.then_some(&pb),
    };
    let grads = DilatedWeights {
        weight: &gw,
        bias: has_bias.then_some(&gb),
    };
    let mut list = CommandList::new();
    conv.record_forward(g, &mut list, &wts, &tx, &ty).expect("forward");
    conv.record_backward_data(g, &mut list, &pw, &tdy, &tdx, false)
        .expect("backward data");
    conv.record_backward_data(g, &mut list, &pw, &tdy, &tacc, true)
        .expect("backward data, accumulated");
    conv.record_backward_weight(g, &mut list, &grads, &tx, &tdy)
        .expect("backward weight");
    g.run(&list).expect("run");
    let (y, dx, acc) = (read(g, &ty), read(g, &tdx), read(g, &tacc));
    let grads = g.read_range(&gbuf, 0, flat.len()).expect("grads");
    g.run(&list).expect("run again");
    let again = g.read_range(&gbuf, 0, flat.len()).expect("grads");
    let same = bits(&y) == bits(&read(g, &ty)) && bits(&dx) == bits(&read(g, &tdx)) && bits(&grads) == bits(&again);
    DilatedGot { y, dx, acc, grads, same }
}

fn dilated_case(dil: usize, bias: bool) {
    use ddlmvs::nn::ConvKind;
    use ddlmvs::nn::conv_dilated::DilatedConv;
    use ddlmvs::nn::conv_train::*;
    let g = gpu();
    let (b, cin, cout, h, w) = (2, 8, 6, 7, 9);
    let kind = ConvKind::Conv {
        k: 3,
        stride: 1,
        pad: dil,
        dil,
    };
    let geom = ConvGeom { cin, cout, kind, bias };
    let conv = DilatedConv { geom, b, h, w };
    let mut rng = Rng::new(90 + dil as u64);
    let d = DilatedData {
        x: rng.vec(b * cin * h * w, -1.0, 1.0),
        weight: rng.vec(cout * cin * 9, -0.5, 0.5),
        bias: rng.vec(cout, -0.5, 0.5),
        dy: rng.vec(b * cout * h * w, -1.0, 1.0),
        base: rng.vec(b * cin * h * w, -1.0, 1.0),
    };
    let got = dilated_gpu(&g, &conv, &d);
    let (nw, boff) = (d.weight.len(), dilated_bias_off(&d));
    let (gdw, gdb) = (&got.grads[DW_OFF..DW_OFF + nw], &got.grads[boff..]);
    let cy = conv_forward_cpu(&geom, &d.x, b, h, w, &d.weight, bias.then_some(&d.bias[..]));
    let cdx = conv_backward_data_cpu(&geom, &d.dy, b, h, w, &d.weight);
    let cacc: Vec<f32> = d.base.iter().zip(&cdx).map(|(a, v)| a + v).collect();
    let (cdw, cdb) = conv_backward_weight_cpu(&geom, &d.x, &d.dy, b, h, w);
    let (ry, rdx) = (max_diff(&got.y, &cy).1, max_diff(&got.dx, &cdx).1);
    let (racc, rdw) = (max_diff(&got.acc, &cacc).1, max_diff(gdw, &cdw).1);
    let rdb = if bias { max_diff(gdb, &cdb).1 } else { 0.0 };
    let outside = got.grads[..DW_OFF].iter().chain(&got.grads[DW_OFF + nw..boff]);
    let untouched = outside.chain(if bias { &[][..] } else { gdb }).all(|&v| v == 7.0);

    let (x64, w64, r64) = (f64s(&d.x), f64s(&d.weight), f64s(&d.dy));
    let b64 = bias.then(|| f64s(&d.bias));
    let loss = |xv: &[f64], wv: &[f64]| dot(&r64, &conv_forward_f64(&geom, xv, b, h, w, wv, b64.as_deref()));
    let ex = rel64(
        &conv_backward_data_f64(&geom, &r64, b, h, w, &w64),
        &central(&x64, 1e-3, &|v| loss(v, &w64)),
    );
    let ew = rel64(
        &conv_backward_weight_f64(&geom, &x64, &r64, b, h, w).0,
        &central(&w64, 1e-3, &|v| loss(&x64, v)),
    );
    println!(
        "conv_dilated dil {dil} bias {bias}: gpu vs cpu y {ry:.2e} dx {rdx:.2e} dx accumulated {racc:.2e} dw {rdw:.2e} db {rdb:.2e} (tol 1e-5); other slots untouched: {untouched}; same bits twice: {}",
        got.same
    );
    println!("conv_dilated dil {dil}: f64 twins vs central differences dx {ex:.2e} dw {ew:.2e} (tol 1e-9, linear)");
    assert!(untouched, "gradient buffer written outside the slices");
    assert!(got.same, "two runs differ");
    assert!(
        ry <= 1e-5 && rdx <= 1e-5 && racc <= 1e-5 && rdw <= 1e-5 && rdb <= 1e-5,
        "gpu vs cpu"
    );
    assert!(ex <= 1e-9 && ew <= 1e-9, "f64 twins vs central differences");
}

#[test]
fn dilated_conv_matches_cpu_and_differences() {
    dilated_case(2, true);
    dilated_case(3, false);
}

#[test]
fn dilated_conv_refuses_a_shape_changing_geometry() {
    use ddlmvs::nn::conv_dilated::*;
    use ddlmvs::nn::conv_train::ConvGeom;
    let g = gpu();
    let conv = DilatedConv {
        geom: ConvGeom::conv(4, 4, 3, 1, 0, false),
        b: 1,
        h: 5,
        w: 5,
    };
    let t = g.tensor(&[100]);
    let pw = ddlmvs::nn::fmap::ParamSlice {
        buf: t.buffer.clone(),
        offset: 0,
        len: 4 * 4 * 9,
    };
    let wts = DilatedWeights { weight: &pw, bias: None };
    let err = conv
        .record_forward(&g, &mut CommandList::new(), &wts, &t, &t)
        .expect_err("padding 0 accepted");
    println!("refused: {err}");
    assert!(err.to_string().contains("size-preserving"));
}

// ---- the chain: aggregation -> softmax -> regression ----------------------------------------

/// The training forward composed from the twins (depth weights, aggregated
/// score, softmax and regression) equals the inference twin of pm_score; the
/// GPU backward chain regress_bwd -> aggregate_bwd matches central
/// differences of the composed f64 forward, depth weights held fixed as the
/// original detaches them.
#[test]
fn regression_and_aggregation_chain_matches_differences() {
    use ddlmvs::nn::patchmatch_ops::{EvalOffsets, PmParams, PmShape, Regression, ScoreInputs, score_cpu};
    let g = gpu();
    let k = agg_case();
    let s = k.s;
    let hw = s.w * s.h;
    let rs = RegressShape { b: 1, nh: s.nh, hw };
    let prm = PmParams::new(0.5, 0.8, 0.025, None, 0);
    let host = ScoreInputs {
        hyp: &k.hyp[..],
        cost: &k.cost[..],
        fw: &k.fw[..],
        eval: EvalOffsets {
            offsets: &k.offsets[..],
            dilation: s.ed,
        },
    };
    let shape = PmShape {
        h: s.h,
        w: s.w,
        c: 4,
        g: 1,
    };
    let reg = Regression {
        sigma: s.sigma,
        inverse: false,
    };
    let (p_inf, d_inf) = score_cpu(&prm, &host, shape, reg);
    let dw = depth_weights_cpu(&k.hyp, &k.offsets, s);
    let score = aggregate_score_t(&k.cost, &k.fw, &k.offsets, &dw, s);
    let (prob, depth) = regress_t(&score, &k.hyp, rs, false);
    let (fp, fd) = (max_diff(&prob, &p_inf).1, max_diff(&depth, &d_inf).1);

    let ddepth = Rng::new(42).vec(hw, -1.0, 1.0);
    let up = |v: &[f32]| g.upload(&[v.len()], v);
    let (tp, th, tdd, tc, tf, to) = (up(&prob), up(&k.hyp), up(&ddepth), up(&k.cost), up(&k.fw), up(&k.offsets));
    let (tds, tdh) = (g.tensor(&[s.nh * hw]), g.tensor(&[s.nh * hw]));
    let mut list = CommandList::new();
    let r = RegressBwd {
        prob: &tp,
        hyp: &th,
        ddepth: &tdd,
        dscore: &tds,
        dhyp: &tdh,
        shape: rs,
        inverse: false,
    };
    record_regress_bwd(&g, &mut list, &r).expect("regress");
    let [dcost, dfw, doff] = record_aggregate(&g, &mut list, [&th, &tc, &tf, &to, &tds], s);
    g.run(&list).expect("run");
    let (gc, gf, go) = (f64s(&read(&g, &dcost)), f64s(&read(&g, &dfw)), f64s(&read(&g, &doff)));

    let (c64, f64v, o64, h64, r64) = (f64s(&k.cost), f64s(&k.fw), f64s(&k.offsets), f64s(&k.hyp), f64s(&ddepth));
    let loss = |c: &[f64], f: &[f64], o: &[f64]| dot(&r64, &regress_t(&aggregate_score_t(c, f, o, &dw, s), &h64, rs, false).1);
    let ec = rel64(&gc, &central(&c64, 1e-6, &|x| loss(x, &f64v, &o64)));
    let ef = rel64(&gf, &central(&f64v, 1e-6, &|x| loss(&c64, x, &o64)));
    let eo = rel64(&go, &central(&o64, 1e-7, &|x| loss(&c64, &f64v, x)));
    println!("chain forward: twins composed vs the inference twin prob {fp:.2e} depth {fd:.2e} (tol 1e-5)");
    println!(
        "chain backward: gpu vs central differences of the f64 forward dcost {ec:.2e} dfw {ef:.2e} doffsets {eo:.2e} (tol 1e-5, f32 gradients)"
    );
    assert!(fp <= 1e-5 && fd <= 1e-5, "training forward differs from the inference twin");
    assert!(ec <= 1e-5 && ef <= 1e-5 && eo <= 1e-5, "gpu chain vs central differences");
}
