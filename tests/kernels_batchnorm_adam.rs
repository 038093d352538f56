//! Train-mode BatchNorm (+ fused ReLU) and Adam: GPU kernels against their
//! CPU twins, the CPU BatchNorm backward against f64 finite differences, the
//! CPU Adam against hand-computed first-step values, and determinism.

mod common;
use std::time::Instant;

use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::nn::batchnorm::{
    BN_EPS, BN_MOMENTUM, BnBackward, BnForward, BnParams, BnStats, bn_backward_cpu_map, bn_forward_cpu, bn_running_update_cpu,
    record_bn_backward_pass, record_bn_forward,
};
use ddlmvs::nn::fmap::{Fmap, HostMap, ParamSlice};
use ddlmvs::train::adam::{Adam, AdamConfig, adam_step_cpu, step_scalars};

/// Filler of the elements of a buffer outside the views under test.
const SENTINEL: f32 = -1234.5;

type Shape = (usize, usize, usize, usize);

/// One `[b, ctot, h, w]` buffer that starts `lead` elements in and holds
/// dense `[b, c, h, w]` maps as channel ranges (a concatenation); every other
/// element is SENTINEL.
struct Concat {
    tensor: GpuTensor,
    views: Vec<Fmap>,
    initial: Vec<f32>,
}

fn concat(g: &Gpu, (b, c, h, w): Shape, ctot: usize, lead: usize, parts: &[(usize, &[f32])]) -> Concat {
    let (hw, bstride) = (h * w, ctot * h * w);
    let mut initial = vec![SENTINEL; lead + b * bstride + 3];
    for &(c0, data) in parts {
        assert!(c0 + c <= ctot, "test layout: channels {c0}.. do not fit {ctot}");
        for i in 0..b {
            let dst = lead + i * bstride + c0 * hw;
            initial[dst..dst + c * hw].copy_from_slice(&data[i * c * hw..(i + 1) * c * hw]);
        }
    }
    let tensor = g.upload(&[initial.len()], &initial);
    let view = |c0: usize| Fmap {
        buf: tensor.buffer.clone(),
        offset: lead + c0 * hw,
        bstride,
        b,
        c,
        h,
        w,
    };
    let views = parts.iter().map(|&(c0, _)| view(c0)).collect();
    Concat { tensor, views, initial }
}

impl Concat {
    /// View `i`'s contents, after checking that every element outside it kept its initial value.
    fn read_checked(&self, g: &Gpu, i: usize, what: &str) -> Vec<f32> {
        let all = g.read(&self.tensor).unwrap();
        let f = &self.views[i];
        let per = f.c * f.plane();
        let inside = |k: usize| k >= f.offset && (k - f.offset) % f.bstride < per && (k - f.offset) / f.bstride < f.b;
        let touched = (0..all.len())
            .filter(|&k| !inside(k) && all[k].to_bits() != self.initial[k].to_bits())
            .count();
        assert_eq!(touched, 0, "{what}: {touched} elements outside the view changed");
        f.read(g).unwrap()
    }
}

/// One layer's parameters in a flat buffer: [lead][gamma][beta][running_mean][running_var][tail].
struct Layer {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    rmean: Vec<f32>,
    rvar: Vec<f32>,
    p: BnParams,
}

fn layer(g: &Gpu, rng: &mut Rng, c: usize) -> Layer {
    let lead = 5;
    let (gamma, beta, rmean, rvar) = (
        rng.vec(c, 0.5, 1.5),
        rng.vec(c, -0.3, 0.3),
        rng.vec(c, -0.2, 0.2),
        rng.vec(c, 0.5, 2.0),
    );
    let mut flat = rng.vec(lead, -1.0, 1.0);
    for v in [&gamma, &beta, &rmean, &rvar] {
        flat.extend_from_slice(v);
    }
    flat.extend(rng.vec(3, -1.0, 1.0));
    let t = g.upload(&[flat.len()], &flat);
    let s = |k: usize| ParamSlice::new(t.buffer.clone(), lead + k * c, c);
    let p = BnParams {
        gamma: s(0),
        beta: s(1),
        running_mean: s(2),
        running_var: s(3),
    };
    Layer {
        gamma,
        beta,
        rmean,
        rvar,
        p,
    }
}

fn read_slice(g: &Gpu, s: &ParamSlice) -> Vec<f32> {
    g.read_range(&s.buf, s.offset, s.len).unwrap()
}

/// Random input with a channel-dependent offset and scale (so that means and
/// variances differ between channels and the mean is not small).
fn input(rng: &mut Rng, (b, c, h, w): Shape) -> Vec<f32> {
    let (mu, sd) = (rng.vec(c, -2.0, 2.0), rng.vec(c, 0.2, 3.0));
    let mut x = rng.vec(b * c * h * w, -1.0, 1.0);
    for (k, v) in x.iter_mut().enumerate() {
        let ch = (k / (h * w)) % c;
        *v = mu[ch] + sd[ch] * *v;
    }
    x
}

fn invstd_cpu(var: &[f32]) -> Vec<f32> {
    var.iter().map(|&v| (1.0 / (v as f64 + BN_EPS as f64).sqrt()) as f32).collect()
}

fn rel(got: &[f32], want: &[f32]) -> f32 {
    max_diff(got, want).1
}

/// Forward on views inside larger buffers; y, mean, invstd and the running statistics against the CPU.
fn check_forward(shape: Shape, relu: bool, update: bool, seed: u64) {
    let g = gpu();
    let mut rng = Rng::new(seed);
    let (b, c, h, w) = shape;
    let x = input(&mut rng, shape);
    let l = layer(&g, &mut rng, c);
    // x and y: channel ranges of one buffer, y after x with a gap
    let xy = concat(&g, shape, 2 * c + 5, 7, &[(2, &x), (c + 4, &vec![SENTINEL; x.len()])]);
    let mut list = CommandList::new();
    let fwd = BnForward {
        x: &xy.views[0],
        params: &l.p,
        update_running: update,
        relu,
        y: &xy.views[1],
    };
    let stats = record_bn_forward(&g, &mut list, "bn_fwd", &fwd);
    g.run(&list).unwrap();
    let (y_want, mean_want, var_want) = bn_forward_cpu(HostMap { data: &x, b, c, h, w }, &l.gamma, &l.beta, relu);
    let y = xy.read_checked(&g, 1, "y");
    let (mean, invstd) = stats.read(&g).unwrap();
    let (ry, rm, ri) = (rel(&y, &y_want), rel(&mean, &mean_want), rel(&invstd, &invstd_cpu(&var_want)));
    let (mut rm_want, mut rv_want) = (l.rmean.clone(), l.rvar.clone());
    if update {
        bn_running_update_cpu(&mut rm_want, &mut rv_want, &mean_want, &var_want, b * h * w, BN_MOMENTUM);
    }
    let (rm_got, rv_got) = (read_slice(&g, &l.p.running_mean), read_slice(&g, &l.p.running_var));
    let (rrm, rrv) = (rel(&rm_got, &rm_want), rel(&rv_got, &rv_want));
    println!(
        "forward {shape:?} relu {relu} update {update}: rel. max |gpu-cpu| y {ry:.2e}, mean {rm:.2e}, invstd {ri:.2e}, \
         running mean {rrm:.2e}, running var {rrv:.2e}; tolerance 2e-5 (y), 1e-5 (statistics)"
    );
    assert!(ry < 2e-5 && rm < 1e-5 && ri < 1e-5, "forward mismatch");
    assert!(rrm < 1e-5 && rrv < 1e-5, "running statistics mismatch");
    if !update {
        assert!(
            rm_got == l.rmean && rv_got == l.rvar,
            "running statistics changed without update_running"
        );
    }
    let (g2, b2) = (read_slice(&g, &l.p.gamma), read_slice(&g, &l.p.beta));
    assert!(g2 == l.gamma && b2 == l.beta, "gamma / beta changed");
}

#[test]
fn bn_forward_matches_cpu_on_channel_ranges() {
    // 63-element planes (one short chunk), 391-element planes (two chunks, the
    // second partial, not a multiple of 8)
    check_forward((2, 5, 7, 9), false, false, 1);
    check_forward((2, 5, 7, 9), true, true, 2);
    check_forward((3, 6, 17, 23), true, false, 3);
    check_forward((3, 6, 17, 23), false, true, 4);
}

#[test]
fn bn_forward_wide_small_map_matches_cpu() {
    check_forward((4, 128, 32, 40), true, true, 5);
}

struct Backward {
    dx: Vec<f32>,
    dgamma: Vec<f32>,
    dbeta: Vec<f32>,
}

/// Forward + backward recorded on channel ranges: x and y share one buffer,
/// dx and dy another (dx before dy), dgamma and dbeta sit in a flat gradient buffer.
struct Graph {
    list: CommandList,
    xy: Concat,
    dxy: Concat,
    grads: GpuTensor,
    dgamma: ParamSlice,
    dbeta: ParamSlice,
    _stats: BnStats,
}

fn graph(g: &Gpu, l: &Layer, x: &[f32], dy: &[f32], shape: Shape, relu: bool, update: bool) -> Graph {
    let c = shape.1;
    let xy = concat(g, shape, 2 * c + 2, 3, &[(1, x), (c + 2, &vec![SENTINEL; x.len()])]);
    let dxy = concat(g, shape, 2 * c + 4, 5, &[(c + 3, dy), (1, &vec![SENTINEL; x.len()])]);
    let (xv, yv, dyv, dxv) = (&xy.views[0], &xy.views[1], &dxy.views[0], &dxy.views[1]);
    let grads = g.upload(&[2 * c + 9], &vec![SENTINEL; 2 * c + 9]);
    let dgamma = ParamSlice::new(grads.buffer.clone(), 3, c);
    let dbeta = ParamSlice::new(grads.buffer.clone(), 5 + c, c);
    let mut list = CommandList::new();
    let fwd = BnForward {
        x: xv,
        params: &l.p,
        update_running: update,
        relu,
        y: yv,
    };
    let stats = record_bn_forward(g, &mut list, "bn_fwd", &fwd);
    let bwd = BnBackward {
        x: xv,
        y: yv,
        dy: dyv,
        params: &l.p,
        stats: &stats,
        relu,
        dx: dxv,
        dgamma: &dgamma,
        dbeta: &dbeta,
    };
    record_bn_backward_pass(g, &mut list, "bn_bwd", &bwd);
    Graph {
        list,
        xy,
        dxy,
        grads,
        dgamma,
        dbeta,
        _stats: stats,
    }
}

impl Graph {
    fn read(&self, g: &Gpu) -> (Vec<f32>, Backward) {
        let y = self.xy.read_checked(g, 1, "y");
        let dx = self.dxy.read_checked(g, 1, "dx");
        let all = g.read(&self.grads).unwrap();
        let c = self.dgamma.len;
        let outside = |k: usize| !(3..3 + c).contains(&k) && !(5 + c..5 + 2 * c).contains(&k);
        assert!(
            (0..all.len()).filter(|&k| outside(k)).all(|k| all[k] == SENTINEL),
            "gradient buffer written outside dgamma / dbeta"
        );
        (
            y,
            Backward {
                dx,
                dgamma: read_slice(g, &self.dgamma),
                dbeta: read_slice(g, &self.dbeta),
            },
        )
    }
}

fn compare_backward(what: &str, got: &Backward, want: &Backward) {
    let (rx, rg, rb) = (rel(&got.dx, &want.dx), rel(&got.dgamma, &want.dgamma), rel(&got.dbeta, &want.dbeta));
    println!("{what}: rel. max |gpu-cpu| dx {rx:.2e}, dgamma {rg:.2e}, dbeta {rb:.2e}; tolerance 1e-5 (dx), 2e-5 (dgamma, dbeta)");
    assert!(rx < 1e-5 && rg < 2e-5 && rb < 2e-5, "{what}: backward mismatch");
}

fn check_backward(shape: Shape, relu: bool, seed: u64) {
    let g = gpu();
    let mut rng = Rng::new(seed);
    let (b, c, h, w) = shape;
    let x = input(&mut rng, shape);
    let dy = rng.vec(x.len(), -1.0, 1.0);
    let l = layer(&g, &mut rng, c);
    let gr = graph(&g, &l, &x, &dy, shape, relu, false);
    g.run(&gr.list).unwrap();
    let (y, got) = gr.read(&g);
    let (y_want, _, _) = bn_forward_cpu(HostMap { data: &x, b, c, h, w }, &l.gamma, &l.beta, relu);
    // the ReLU mask comes from the y handed to the backward (the GPU's): an
    // element within rounding of 0 may be clipped on one side only
    let (dx, dgamma, dbeta) = bn_backward_cpu_map(HostMap { data: &x, b, c, h, w }, &y, &dy, &l.gamma, relu);
    assert!(rel(&y, &y_want) < 2e-5);
    compare_backward(&format!("backward {shape:?} relu {relu}"), &got, &Backward { dx, dgamma, dbeta });
}

#[test]
fn bn_backward_matches_cpu_on_channel_ranges() {
    check_backward((2, 5, 7, 9), false, 11);
    check_backward((2, 5, 7, 9), true, 12);
    check_backward((3, 6, 17, 23), true, 13);
}

#[test]
fn bn_backward_wide_small_map_matches_cpu() {
    check_backward((4, 128, 32, 40), true, 14);
}

/// [4, 8, 256, 320] (1,280 chunks per channel): GPU against CPU, two runs of the
/// same recorded list give the same bits, and the running statistics see both updates.
#[test]
fn bn_big_map_matches_cpu_and_is_deterministic() {
    let g = gpu();
    let shape = (4, 8, 256, 320);
    let (b, c, h, w) = shape;
    let mut rng = Rng::new(21);
    let x = input(&mut rng, shape);
    let dy = rng.vec(x.len(), -1.0, 1.0);
    let l = layer(&g, &mut rng, c);
    let gr = graph(&g, &l, &x, &dy, shape, true, true);
    g.prepare(&gr.list).unwrap();
    let t = Instant::now();
    g.run(&gr.list).unwrap();
    let first_s = t.elapsed().as_secs_f64();
    let (y1, got1) = gr.read(&g);
    g.run(&gr.list).unwrap();
    let (y2, got2) = gr.read(&g);
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
    let bits = same(&y1, &y2) && same(&got1.dx, &got2.dx) && same(&got1.dgamma, &got2.dgamma) && same(&got1.dbeta, &got2.dbeta);
    println!("big map: second run bit-identical to the first: {bits} (required)");
    assert!(bits, "two runs of the same list differ");

    let (y_want, mean, var) = bn_forward_cpu(HostMap { data: &x, b, c, h, w }, &l.gamma, &l.beta, true);
    let (dx, dgamma, dbeta) = bn_backward_cpu_map(HostMap { data: &x, b, c, h, w }, &y1, &dy, &l.gamma, true);
    let ry = rel(&y1, &y_want);
    println!("big map {shape:?}: rel. max |gpu-cpu| y {ry:.2e} (tolerance 2e-5)");
    assert!(ry < 2e-5);
    compare_backward("big map backward", &got1, &Backward { dx, dgamma, dbeta });
    let (mut rm, mut rv) = (l.rmean.clone(), l.rvar.clone());
    for _ in 0..2 {
        bn_running_update_cpu(&mut rm, &mut rv, &mean, &var, b * h * w, BN_MOMENTUM);
    }
    let (rrm, rrv) = (
        rel(&read_slice(&g, &l.p.running_mean), &rm),
        rel(&read_slice(&g, &l.p.running_var), &rv),
    );
    println!("big map running statistics after two runs: rel. diff mean {rrm:.2e}, var {rrv:.2e} (tolerance 1e-5)");
    assert!(rrm < 1e-5 && rrv < 1e-5);

    let timed = g.run_timed(&gr.list).unwrap();
    let ms = |label: &str| timed.iter().find(|e| e.0 == label).map(|e| e.1 * 1e3).unwrap_or(f64::NAN);
    println!(
        "big map timings on {}: forward {:.1} ms, backward {:.1} ms; first run (both) {:.1} ms",
        g.adapter_name,
        ms("bn_fwd"),
        ms("bn_bwd"),
        first_s * 1e3
    );
}

// ---- finite differences of the CPU backward ---------------------------------

/// f64 train-mode BatchNorm (+ ReLU) of a dense map, straight from the definition.
fn bn_f64(x: &[f64], (b, c, h, w): Shape, gamma: &[f64], beta: &[f64], relu: bool) -> (Vec<f64>, Vec<f64>) {
    let hw = h * w;
    let n = (b * hw) as f64;
    let idx = |ch: usize| (0..b).flat_map(move |i| (i * c + ch) * hw..(i * c + ch + 1) * hw);
    let (mut y, mut pre) = (vec![0f64; x.len()], vec![0f64; x.len()]);
    for ch in 0..c {
        let mean = idx(ch).map(|k| x[k]).sum::<f64>() / n;
        let var = idx(ch).map(|k| (x[k] - mean).powi(2)).sum::<f64>() / n;
        let invstd = 1.0 / (var + BN_EPS as f64).sqrt();
        for k in idx(ch) {
            pre[k] = (x[k] - mean) * invstd * gamma[ch] + beta[ch];
            y[k] = if relu { pre[k].max(0.0) } else { pre[k] };
        }
    }
    (y, pre)
}

fn fd_check(relu: bool, seed: u64) {
    let shape = (2, 3, 3, 4);
    let (b, c, h, w) = shape;
    let mut rng = Rng::new(seed);
    let x = input(&mut rng, shape);
    let (gamma, beta) = (rng.vec(c, 0.5, 1.5), rng.vec(c, -0.3, 0.3));
    let r = rng.vec(x.len(), -1.0, 1.0); // L = Σ r · y
    let (y, _, _) = bn_forward_cpu(HostMap { data: &x, b, c, h, w }, &gamma, &beta, relu);
    let (dx, dgamma, dbeta) = bn_backward_cpu_map(HostMap { data: &x, b, c, h, w }, &y, &r, &gamma, relu);

    let to64 = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
    let (x64, g64, b64, r64) = (to64(&x), to64(&gamma), to64(&beta), to64(&r));
    let (_, pre) = bn_f64(&x64, shape, &g64, &b64, relu);
    let kink = pre.iter().map(|v| v.abs()).fold(f64::MAX, f64::min);
    assert!(
        !relu || kink > 1e-3,
        "a pre-activation ({kink:e}) is too close to the ReLU kink for finite differences"
    );
    let loss = |x: &[f64], gm: &[f64], bt: &[f64]| bn_f64(x, shape, gm, bt, relu).0.iter().zip(&r64).map(|(a, b)| a * b).sum::<f64>();
    let step = 1e-5;
    let central = |f: &dyn Fn(f64) -> f64| (f(step) - f(-step)) / (2.0 * step);
    let fd_x: Vec<f64> = (0..x.len())
        .map(|i| {
            central(&|e| {
                let mut xp = x64.clone();
                xp[i] += e;
                loss(&xp, &g64, &b64)
            })
        })
        .collect();
    let fd_param = |which: usize| -> Vec<f64> {
        (0..c)
            .map(|i| {
                central(&|e| {
                    let (mut gp, mut bp) = (g64.clone(), b64.clone());
                    if which == 0 {
                        gp[i] += e
                    } else {
                        bp[i] += e
                    }
                    loss(&x64, &gp, &bp)
                })
            })
            .collect()
    };
    let err = |an: &[f32], fd: &[f64]| {
        let scale = fd.iter().map(|v| v.abs()).fold(1e-12, f64::max);
        an.iter().zip(fd).map(|(a, f)| (*a as f64 - f).abs()).fold(0.0, f64::max) / scale
    };
    let (ex, eg, eb) = (err(&dx, &fd_x), err(&dgamma, &fd_param(0)), err(&dbeta, &fd_param(1)));
    println!(
        "finite differences (f64, h = {step:e}) vs CPU backward, relu {relu}: rel. max error dx {ex:.2e}, dgamma {eg:.2e}, dbeta {eb:.2e}; \
         tolerance 1e-4; closest pre-activation to 0: {kink:.3e}"
    );
    assert!(
        ex < 1e-4 && eg < 1e-4 && eb < 1e-4,
        "analytic gradient disagrees with finite differences"
    );
}

#[test]
fn bn_cpu_backward_matches_finite_differences() {
    fd_check(false, 31);
    fd_check(true, 32);
}

// ---- Adam --------------------------------------------------------------------

/// Distance in units in the last place (same-sign finite values; large otherwise).
fn ulps(a: f32, b: f32) -> u32 {
    if a == b {
        return 0;
    }
    if a.is_sign_negative() != b.is_sign_negative() {
        return u32::MAX;
    }
    (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
}

/// Gradients over many magnitudes, with zeros.
fn grads(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            if i % 97 == 0 {
                return 0.0;
            }
            let e = rng.range(-9.0, 1.0);
            rng.range(-1.0, 1.0) * 10f32.powf(e)
        })
        .collect()
}

#[test]
fn adam_gpu_matches_cpu_over_three_steps() {
    let g = gpu();
    let n = 807_000;
    let mut rng = Rng::new(41);
    let mut p = rng.vec(n, -1.0, 1.0);
    let (mut m, mut v) = (vec![0f32; n], vec![0f32; n]);
    // params and moments at offsets in their buffers; the moments share one buffer
    let pt = g.upload(&[n + 11], &[vec![0.5; 11], p.clone()].concat());
    let mvt = g.upload(&[2 * n + 4], &vec![0.0; 2 * n + 4]);
    let gt = g.tensor(&[n + 2]);
    let ps = ParamSlice::new(pt.buffer.clone(), 11, n);
    let gs = ParamSlice::new(gt.buffer.clone(), 2, n);
    let ms = ParamSlice::new(mvt.buffer.clone(), 1, n);
    let vs = ParamSlice::new(mvt.buffer.clone(), n + 3, n);
    let cfg = AdamConfig::default();
    let adam = Adam::new(&g, cfg);
    let mut list = CommandList::new();
    adam.record_step(&g, &mut list, &ps, &gs, &ms, &vs);
    g.prepare(&list).unwrap();
    let exact_required = g.adapter_name.to_lowercase().contains("llvmpipe");
    let mut step_ms = Vec::new();
    for t in 1..=3u64 {
        let gr = grads(&mut rng, n);
        g.write(&gt, &[vec![0.0; 2], gr.clone()].concat());
        adam.set_step(&g, t);
        let t0 = Instant::now();
        g.run(&list).unwrap();
        step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        adam_step_cpu(&cfg, t, &mut p, &gr, &mut m, &mut v);
        let worst = |s: &ParamSlice, want: &[f32]| read_slice(&g, s).iter().zip(want).map(|(a, b)| ulps(*a, *b)).max().unwrap();
        let (up, um, uv) = (worst(&ps, &p), worst(&ms, &m), worst(&vs, &v));
        let limit = if exact_required { 0 } else { 2 };
        println!(
            "Adam step {t}: max ulp |gpu-cpu| params {up}, m {um}, v {uv}; tolerance {limit} ulp ({})",
            if exact_required { "bit-exact on lavapipe" } else { "other adapter" }
        );
        assert!(up <= limit && um <= limit && uv <= limit, "Adam step {t} differs");
    }
    assert_eq!(g.read_range(&pt.buffer, 0, 11).unwrap(), vec![0.5; 11], "Adam wrote outside params");
    println!(
        "Adam over {n} parameters: {:.1} / {:.1} / {:.1} ms per step (run and wait)",
        step_ms[0], step_ms[1], step_ms[2]
    );
}

#[test]
fn adam_cpu_first_step_matches_hand_computation() {
    let cfg = AdamConfig::default();
    assert_eq!(
        cfg,
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8
        }
    );
    let (step_size, bc2_sqrt) = step_scalars(&cfg, 1);
    println!("step 1 scalars: step_size {step_size:e} (want 1e-2), bc2_sqrt {bc2_sqrt:e} (want sqrt(1e-3))");
    assert!((step_size as f64 / 1e-2 - 1.0).abs() < 1e-7 && (bc2_sqrt as f64 / 1e-3f64.sqrt() - 1.0).abs() < 1e-7);
    let g = [0.5f32, -2.0, 1e-3, -3e-7, 1e-9, 0.0, 40.0];
    let p0 = [0.25f32, -0.75, 1.0, 0.0, 0.5, -0.125, 2.0];
    let (mut p, mut m, mut v) = (p0, [0f32; 7], [0f32; 7]);
    adam_step_cpu(&cfg, 1, &mut p, &g, &mut m, &mut v);
    let mut worst = 0f64;
    for i in 0..g.len() {
        // m1 = 0.1 g, v1 = 0.001 g², denom = |g| + eps: p1 = p0 - 1e-3 g / (|g| + 1e-8) ≈ p0 - 1e-3 sign(g)
        let gi = g[i] as f64;
        let want = p0[i] as f64 - 1e-3 * gi / (gi.abs() + 1e-8);
        let tol = 1e-9 + f32::EPSILON as f64 * (p0[i] as f64).abs().max(1e-3);
        let e = (p[i] as f64 - want).abs();
        worst = worst.max(e / tol);
        assert!(e <= tol, "g = {}: p1 = {} want {want}", g[i], p[i]);
        assert!((m[i] as f64 - 0.1 * gi).abs() <= 1e-6 * gi.abs(), "m1 for g = {}", g[i]);
        assert!((v[i] as f64 - 1e-3 * gi * gi).abs() <= 1e-6 * gi * gi, "v1 for g = {}", g[i]);
    }
    let moved: Vec<String> = (0..g.len()).map(|i| format!("{:.3e}", p[i] - p0[i])).collect();
    println!("first-step moves for g = {g:?}: {moved:?}; worst error / tolerance {worst:.3}");
    assert!(
        ((p[0] - p0[0]) as f64 + 1e-3).abs() < 1e-7 && p[5] == p0[5],
        "first step is not ≈ -lr·sign(g)"
    );
}

#[test]
#[should_panic(expected = "steps count from 1")]
fn adam_rejects_step_zero() {
    step_scalars(&AdamConfig::default(), 0);
}
