//! DDL-MVS mixture activations (train forward / backward) and the training
//! loss of SPEC 7: GPU against the CPU twins on batched random cases, the CPU
//! chain Z -> mixture -> loss against f64 central differences, and the loss and
//! its output gradients against the reference training step.

mod common;
use std::sync::Arc;

use common::{Rng, chosen_mode, gpu, max_diff, ref_tensor, reference_file, share_within};
use ddlmvs::gpu::{CommandList, Gpu, GpuBuffer};
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::nn::mixture::{
    MixtureBackward, ch, mixture_backward_cpu, mixture_backward_t, mixture_forward_cpu, mixture_forward_t, record_mixture_backward_pass,
    record_mixture_forward,
};
use ddlmvs::train::loss::{LossConfig, LossMaps, LossTerms, loss_cpu, loss_cpu_t, read_terms, record_loss};

/// Names of the 7 output channels with a gradient, in `ch` order.
const NAMES: [&str; 7] = ["depth", "mu0", "mu1", "sigma0", "sigma1", "pi0", "edge"];

fn storage(g: &Gpu, data: &[f32]) -> Arc<GpuBuffer> {
    let b = g.buffer((data.len() * 4) as u64);
    g.queue.write_buffer(b.raw(), 0, bytemuck::cast_slice(data));
    b
}

/// `data` ([B, C, H, W]) placed as channels `c0..c0 + C` of a zero-filled
/// `[B, ctot, H, W]` buffer, to exercise offsets and batch strides.
fn upload_view(g: &Gpu, data: &[f32], [b, c, h, w]: [usize; 4], c0: usize, ctot: usize) -> Fmap {
    let plane = h * w;
    let mut full = vec![0.0; b * ctot * plane];
    for bi in 0..b {
        full[(bi * ctot + c0) * plane..][..c * plane].copy_from_slice(&data[bi * c * plane..][..c * plane]);
    }
    Fmap::upload(g, b, ctot, h, w, &full).channels(c0..c0 + c)
}

/// Channel `k` of a `[B, C, H, W]` host array, all items concatenated.
fn channel(v: &[f32], b: usize, c: usize, plane: usize, k: usize) -> Vec<f32> {
    (0..b).flat_map(|bi| v[(bi * c + k) * plane..][..plane].to_vec()).collect()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb).max(1e-300)
}

/// Random pre-activations with saturated logits (+-30: tanh = +-1, sigmoid 0 / 1,
/// the sigma clamp) and exact mode ties (pi0 = 0.5 and sigma0 = sigma1).
fn random_z(rng: &mut Rng, b: usize, h: usize, w: usize) -> (Vec<f32>, Vec<usize>) {
    let n = h * w;
    let mut z = rng.vec(b * 6 * n, -4.0, 4.0);
    let mut ties = Vec::new();
    for q in 0..b * n {
        let (bi, i) = (q / n, q % n);
        let at = |c: usize| (bi * 6 + c) * n + i;
        match q % 11 {
            0 => (0..6).for_each(|c| z[at(c)] = if (q + c) % 2 == 0 { 30.0 } else { -30.0 }),
            3 => {
                z[at(4)] = 0.0;
                z[at(3)] = z[at(2)];
                ties.push(q);
            }
            5 => {
                z[at(2)] = -30.0;
                z[at(3)] = -30.0;
                z[at(4)] = 0.0;
                ties.push(q);
            }
            7 => z[at(2)] = -6.0, // clamped at 0.01 without saturating
            _ => {}
        }
    }
    (z, ties)
}

#[test]
fn mixture_forward_and_backward_match_cpu() {
    let g = gpu();
    let (b, h, w) = (2usize, 10usize, 13usize);
    let (dh, dw) = (h.div_ceil(2), w.div_ceil(2));
    let mut rng = Rng::new(5);
    let (z, ties) = random_z(&mut rng, b, h, w);
    let dn = rng.vec(b * dh * dw, -0.2, 1.2);
    let range = [450.0f32, 210.0, 300.0, 80.0];
    let want = mixture_forward_cpu(&z, &dn, &range, b, h, w);
    let zf = upload_view(&g, &z, [b, 6, h, w], 2, 9);
    let dnf = upload_view(&g, &dn, [b, 1, dh, dw], 1, 2);
    let rb = storage(&g, &range);
    let out = Fmap::new(&g, b, 11, h, w).channels(3..11);
    let mut list = CommandList::new();
    record_mixture_forward(&g, &mut list, "mixture", &zf, &dnf, &rb, &out);
    let dout = rng.vec(b * 7 * h * w, -1.0, 1.0);
    let doutf = upload_view(&g, &dout, [b, 7, h, w], 1, 8);
    let dz = Fmap::new(&g, b, 7, h, w).channels(1..7);
    let bwd = MixtureBackward {
        z: &zf,
        out: &out,
        range: &rb,
        dout: &doutf,
        dz: &dz,
    };
    record_mixture_backward_pass(&g, &mut list, "mixture", &bwd);
    g.run(&list).unwrap();
    let got = out.read(&g).unwrap();
    let plane = h * w;
    let mode_g = channel(&got, b, 8, plane, ch::MODE);
    let mode_c = channel(&want, b, 8, plane, ch::MODE);
    let agree = share_within(&mode_g, &mode_c, 0.0);
    let ties_ok = ties.iter().all(|&q| mode_g[q] == 0.0 && mode_c[q] == 0.0);
    println!(
        "mixture forward B={b} {h}x{w}: mode agreement {:.4} (tolerance 1), {} exact ties all choose mode 1: {ties_ok}",
        agree,
        ties.len()
    );
    assert!(agree == 1.0 && ties_ok);
    let mut worst = 0f32;
    for k in 0..7 {
        let (_, rel) = max_diff(&channel(&got, b, 8, plane, k), &channel(&want, b, 8, plane, k));
        worst = worst.max(rel);
    }
    println!("mixture forward: max |gpu - cpu| over channels 0..6, relative to each channel's largest value: {worst:.2e} (tolerance 1e-6)");
    assert!(worst <= 1e-6);
    // backward, from the CPU's forward output (same modes)
    let want_dz = mixture_backward_cpu(&z, &want, &range, &dout, b, h, w);
    let got_dz = dz.read(&g).unwrap();
    let mut worst = 0f32;
    for k in 0..6 {
        let (_, rel) = max_diff(&channel(&got_dz, b, 6, plane, k), &channel(&want_dz, b, 6, plane, k));
        worst = worst.max(rel);
    }
    // Z2 = -30 / -6 is clamped: no gradient at all
    let clamped: Vec<usize> = (0..b * plane)
        .filter(|&q| z[(q / plane * 6 + 2) * plane + q % plane] <= -6.0)
        .collect();
    let zero = clamped.iter().all(|&q| got_dz[(q / plane * 6 + 2) * plane + q % plane] == 0.0);
    println!(
        "mixture backward: max |gpu - cpu| relative to each channel's largest value {worst:.2e} (tolerance 1e-5); dZ2 = 0 on all {} clamped pixels: {zero}",
        clamped.len()
    );
    assert!(worst <= 1e-5 && zero);
    assert!(got.iter().chain(&got_dz).all(|v| v.is_finite()));
}

/// A random batch for the loss: GT planes with steps (edges above tau), ~70 %
/// valid, outputs from the mixture forward of random Z.
struct Case {
    b: usize,
    h: usize,
    w: usize,
    out: Vec<f32>,
    gt: Vec<f32>,
    mask: Vec<f32>,
}

fn random_case(seed: u64, b: usize, h: usize, w: usize) -> Case {
    let mut rng = Rng::new(seed);
    let (z, _) = random_z(&mut rng, b, h, w);
    let (dh, dw) = (h.div_ceil(2), w.div_ceil(2));
    let dn = rng.vec(b * dh * dw, 0.2, 0.8);
    let range = [500.0f32, 40.0, 300.0, 60.0];
    let out = mixture_forward_cpu(&z, &dn, &range, b, h, w);
    let mut gt = Vec::new();
    for bi in 0..b {
        let (dmin, r) = (range[2 * bi], range[2 * bi + 1]);
        for y in 0..h {
            for x in 0..w {
                let step = if x > w / 2 { 12.0 } else { 0.0 };
                gt.push(dmin + 0.5 * r + 0.8 * y as f32 + 0.3 * x as f32 + step + rng.range(-0.6, 0.6));
            }
        }
    }
    let mask = (0..b * h * w).map(|_| if rng.next_f32() < 0.7 { 1.0 } else { 0.0 }).collect();
    Case { b, h, w, out, gt, mask }
}

struct GpuLoss {
    list: CommandList,
    terms: Arc<GpuBuffer>,
    dout: Fmap,
    gt: Fmap,
}

/// Records the loss on `c` with gt and mask as channels 0 and 1 of one buffer
/// and the output inside a wider buffer.
fn record_case(g: &Arc<Gpu>, cfg: &LossConfig, c: &Case) -> GpuLoss {
    let (b, h, w) = (c.b, c.h, c.w);
    let out = upload_view(g, &c.out, [b, 8, h, w], 1, 10);
    let mut gm = Vec::new();
    for bi in 0..b {
        gm.extend_from_slice(&c.gt[bi * h * w..][..h * w]);
        gm.extend_from_slice(&c.mask[bi * h * w..][..h * w]);
    }
    let both = Fmap::upload(g, b, 2, h, w, &gm);
    let terms = g.buffer(32);
    let dout = Fmap::new(g, b, 7, h, w);
    let mut list = CommandList::new();
    let (gt, mask) = (both.channels(0..1), both.channels(1..2));
    let maps = LossMaps {
        out: &out,
        gt: &gt,
        mask: &mask,
        terms: &terms,
        dout: &dout,
    };
    record_loss(g, &mut list, "loss", cfg, &maps);
    GpuLoss {
        list,
        terms,
        dout,
        gt: both,
    }
}

fn terms_rel(a: &LossTerms, b: &LossTerms) -> f32 {
    let fa = [a.total, a.depth, a.smooth, a.edge, a.bimodal, a.count, a.surfaces];
    let fb = [b.total, b.depth, b.smooth, b.edge, b.bimodal, b.count, b.surfaces];
    fa.iter()
        .zip(fb)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1e-6))
        .fold(0.0, f32::max)
}

/// Largest |gpu - cpu| over the 7 channels, relative to each channel's largest magnitude.
fn dout_rel(got: &[f32], want: &[f32], b: usize, plane: usize) -> f32 {
    (0..7)
        .map(|k| max_diff(&channel(got, b, 7, plane, k), &channel(want, b, 7, plane, k)).1)
        .fold(0.0, f32::max)
}

/// The loss with the two terms beyond SPEC 7 switched on.
fn extras() -> LossConfig {
    LossConfig {
        edge_pos: 5.0,
        w_surfaces: 0.5,
        ..LossConfig::default()
    }
}

#[test]
fn loss_matches_cpu_and_replays() {
    loss_matches_cpu_and_replays_with(&LossConfig::default());
}

#[test]
fn loss_with_edge_weight_and_surfaces_matches_cpu_and_replays() {
    let c = random_case(11, 2, 9, 13);
    let (base, _) = loss_cpu(&LossConfig::default(), &c.out, &c.gt, &c.mask, 2, 9, 13);
    let (more, _) = loss_cpu(&extras(), &c.out, &c.gt, &c.mask, 2, 9, 13);
    println!(
        "edge term x5 on edges: {:.4} -> {:.4}; surfaces term {:.4} (0 when off: {})",
        base.edge, more.edge, more.surfaces, base.surfaces
    );
    assert!(base.surfaces == 0.0 && more.surfaces > 0.0 && more.edge > base.edge);
    loss_matches_cpu_and_replays_with(&extras());
}

fn loss_matches_cpu_and_replays_with(cfg: &LossConfig) {
    let g = gpu();
    let cfg = *cfg;
    let (b, h, w) = (2usize, 9usize, 13usize);
    let c = random_case(11, b, h, w);
    let run = record_case(&g, &cfg, &c);
    g.run(&run.list).unwrap();
    let got = read_terms(&g, &run.terms).unwrap();
    let dout = run.dout.read(&g).unwrap();
    let (want, want_d) = loss_cpu(&cfg, &c.out, &c.gt, &c.mask, b, h, w);
    let rt = terms_rel(&got, &want);
    let rd = dout_rel(&dout, &want_d, b, h * w);
    println!("loss B={b} {h}x{w}: gpu {got:?}");
    println!("loss B={b} {h}x{w}: cpu {want:?}");
    println!(
        "loss: max relative term difference {rt:.2e} (tolerance 1e-5); dout max |gpu - cpu| relative to each channel's largest value {rd:.2e} (tolerance 1e-5)"
    );
    assert!(rt <= 1e-5 && rd <= 1e-5);
    assert!(
        want.smooth > 0.0 && want.edge > 0.0 && want.count > 0.0,
        "the case must exercise every term"
    );
    // replay: same bits; then new GT/mask in the same buffers, the same list
    g.run(&run.list).unwrap();
    let again = (read_terms(&g, &run.terms).unwrap(), run.dout.read(&g).unwrap());
    let same = again.0 == got && again.1.iter().zip(&dout).all(|(x, y)| x.to_bits() == y.to_bits());
    let c2 = random_case(12, b, h, w);
    let mut gm = Vec::new();
    for bi in 0..b {
        gm.extend_from_slice(&c2.gt[bi * h * w..][..h * w]);
        gm.extend_from_slice(&c2.mask[bi * h * w..][..h * w]);
    }
    g.queue.write_buffer(run.gt.buf.raw(), 0, bytemuck::cast_slice(&gm));
    let c2 = Case { out: c.out.clone(), ..c2 };
    g.run(&run.list).unwrap();
    let got2 = read_terms(&g, &run.terms).unwrap();
    let (want2, want2_d) = loss_cpu(&cfg, &c2.out, &c2.gt, &c2.mask, b, h, w);
    let rt2 = terms_rel(&got2, &want2);
    let rd2 = dout_rel(&run.dout.read(&g).unwrap(), &want2_d, b, h * w);
    println!(
        "replay: bit-identical rerun {same}; after new GT/mask in the same buffers N {} -> {}, terms within {rt2:.2e}, dout within {rd2:.2e} of the CPU (tolerance 1e-5)",
        got.count, got2.count
    );
    assert!(same && got2.count != got.count && rt2 <= 1e-5 && rd2 <= 1e-5);
}

#[test]
fn loss_without_valid_pixels_is_finite() {
    let g = gpu();
    let cfg = LossConfig::default();
    let mut c = random_case(13, 2, 8, 11);
    c.mask.iter_mut().for_each(|m| *m = 0.0);
    let run = record_case(&g, &cfg, &c);
    g.run(&run.list).unwrap();
    let t = read_terms(&g, &run.terms).unwrap();
    let d = run.dout.read(&g).unwrap();
    let (want, _) = loss_cpu(&cfg, &c.out, &c.gt, &c.mask, 2, 8, 11);
    let plane = 8 * 11;
    let masked_zero = (0..6).all(|k| channel(&d, 2, 7, plane, k).iter().all(|v| *v == 0.0));
    println!("N = 0: gpu {t:?}, cpu {want:?}; masked dout channels all 0: {masked_zero}; every value finite");
    assert!(t.count == 0.0 && t.depth == 0.0 && t.smooth == 0.0 && t.bimodal == 0.0 && t.edge > 0.0);
    assert!((t.total - t.edge).abs() <= 1e-6 * t.edge && masked_zero && d.iter().all(|v| v.is_finite()));
    assert!(terms_rel(&t, &want) <= 1e-5);
}

/// The CPU chain Z -> mixture -> loss in f64: analytic dZ (mixture backward of
/// the loss gradient) against central differences, step 1e-6. The case is
/// drawn (seed after seed) until every non-differentiable point is at least
/// 100x the step's effect away: the mode switch (log peak ratio), the sigma
/// clamp (Z2, Z3 vs logit(0.01)), |D0 second differences| and |Mu - GT| at valid
/// pixels. Pixels whose Z2 = -6 sit deep in the clamp: both sides must give 0.
#[test]
fn chain_gradient_matches_central_differences() {
    chain_gradient_matches_central_differences_with(&LossConfig::default());
}

#[test]
fn chain_gradient_with_edge_weight_and_surfaces_matches_central_differences() {
    chain_gradient_matches_central_differences_with(&extras());
}

fn chain_gradient_matches_central_differences_with(cfg: &LossConfig) {
    let (b, h, w) = (2usize, 6usize, 7usize);
    let n = h * w;
    let cfg = *cfg;
    let step = 1e-6f64;
    let range = [500.0f64, 40.0, 300.0, 60.0];
    let (dh, dw) = (h.div_ceil(2), w.div_ceil(2));
    let eval = |z: &[f64], dn: &[f64], gt: &[f64], mask: &[f64]| {
        let out = mixture_forward_t(z, dn, &range, b, h, w);
        let (t, d) = loss_cpu_t(&cfg, &out, gt, mask, b, h, w);
        (t[0], out, d)
    };
    let mut seed = 100;
    let (z, dn, gt, mask) = loop {
        let mut rng = Rng::new(seed);
        let mut z: Vec<f64> = (0..b * 6 * n).map(|_| rng.range(-2.0, 2.0) as f64).collect();
        for q in 0..b * n {
            let at = |c: usize| (q / n * 6 + c) * n + q % n;
            z[at(5)] = rng.range(-4.0, 0.0) as f64; // small edges: the smoothness weight matters
            if q % 9 == 4 {
                z[at(2)] = -6.0;
            }
        }
        let dn: Vec<f64> = (0..b * dh * dw).map(|_| rng.range(0.2, 0.8) as f64).collect();
        let mut gt = Vec::new();
        for bi in 0..b {
            for y in 0..h {
                for x in 0..w {
                    let up = dn[bi * dh * dw + (y / 2) * dw + x / 2];
                    let jump = if x >= 4 { 8.0 } else { 0.0 };
                    gt.push((up + rng.range(-0.3, 0.3) as f64) * range[2 * bi + 1] + range[2 * bi] + jump);
                }
            }
        }
        let mask: Vec<f64> = (0..b * n).map(|_| if rng.next_f32() < 0.75 { 1.0 } else { 0.0 }).collect();
        let out = mixture_forward_t(&z, &dn, &range, b, h, w);
        let chain = Chain {
            z: &z,
            out: &out,
            gt: &gt,
            mask: &mask,
            range: &range,
            bhw: (b, h, w),
        };
        let margin = kink_margin(&chain);
        if margin > 100.0 * step {
            println!(
                "finite differences: seed {seed}, nearest kink {margin:.2e} away in Z units (required > 100 x step = {:.0e})",
                100.0 * step
            );
            break (z, dn, gt, mask);
        }
        seed += 1;
    };
    let (_, out, dout) = eval(&z, &dn, &gt, &mask);
    let an = mixture_backward_t(&z, &out, &range, &dout, b, h, w);
    let mut worst = 0f64;
    let mut scale = 0f64;
    let mut clamp_zero = true;
    for k in 0..z.len() {
        let mut zp = z.clone();
        zp[k] += step;
        let mut zm = z.clone();
        zm[k] -= step;
        let fd = (eval(&zp, &dn, &gt, &mask).0 - eval(&zm, &dn, &gt, &mask).0) / (2.0 * step);
        worst = worst.max((fd - an[k]).abs());
        scale = scale.max(an[k].abs());
        if (k / n) % 6 == 2 && z[k] == -6.0 {
            clamp_zero &= fd == 0.0 && an[k] == 0.0;
        }
    }
    // the f32 twins along the same chain
    let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
    let range32 = f(&range);
    let out32 = mixture_forward_cpu(&f(&z), &f(&dn), &range32, b, h, w);
    let (_, d32) = loss_cpu(&cfg, &out32, &f(&gt), &f(&mask), b, h, w);
    let an32 = mixture_backward_cpu(&f(&z), &out32, &range32, &d32, b, h, w);
    let (_, rel32) = max_diff(&an32, &f(&an));
    println!(
        "finite differences over {} Z values: max |fd - analytic| {worst:.3e}, relative to the largest gradient {scale:.3e}: {:.2e} (tolerance 1e-6); clamped dZ2 = 0 on both sides: {clamp_zero}; f32 twin vs f64 {rel32:.2e} (tolerance 1e-4)",
        z.len(),
        worst / scale
    );
    assert!(worst <= 1e-6 * scale && clamp_zero && rel32 <= 1e-4);
}

/// One point of the loss chain: the head output `z [B, 6, H, W]`, the
/// mixture outputs `out [B, 8, H, W]`, the GT, its mask and the per-item
/// depth ranges, of size `bhw`.
struct Chain<'a> {
    z: &'a [f64],
    out: &'a [f64],
    gt: &'a [f64],
    mask: &'a [f64],
    range: &'a [f64],
    bhw: (usize, usize, usize),
}

/// Smallest distance, in Z units (metric distances divided by the largest
/// d(metric)/dZ, 4R for a second difference, R for Mu), to a kink of the chain.
fn kink_margin(chain: &Chain) -> f64 {
    let Chain {
        z,
        out,
        gt,
        mask,
        range,
        bhw: (b, h, w),
    } = *chain;
    let n = h * w;
    let logit = (0.01f64 / 0.99).ln();
    let mut m = f64::INFINITY;
    for (q, &valid) in mask.iter().enumerate().take(b * n) {
        let (bi, i) = (q / n, q % n);
        let r = range[2 * bi + 1];
        let o = |c: usize, j: usize| out[(bi * 8 + c) * n + j];
        for c in [2, 3] {
            m = m.min((z[(bi * 6 + c) * n + i] - logit).abs());
        }
        let (pi0, s0, s1) = (o(ch::PI0, i), o(ch::SIGMA0, i), o(ch::SIGMA1, i));
        m = m.min(((pi0 / s0).ln() - ((1.0 - pi0) / s1).ln()).abs() / 4.0);
        if valid <= 0.5 {
            continue;
        }
        let (x, y) = (i % w, i / w);
        // |Mu - t| for t = this pixel's GT and every GT of its 5x5 window (the
        // other-surface term's targets are among them)
        for yy in y.saturating_sub(2)..=(y + 2).min(h - 1) {
            for xx in x.saturating_sub(2)..=(x + 2).min(w - 1) {
                let t = gt[bi * n + yy * w + xx];
                for c in [ch::MU0, ch::MU1] {
                    m = m.min((o(c, i) - t).abs() / r);
                }
            }
        }
        let d = |j: usize| o(ch::DEPTH, j);
        if x >= 1 && x + 1 < w {
            m = m.min((2.0 * d(i) - d(i - 1) - d(i + 1)).abs() / (4.0 * r));
        }
        if y >= 1 && y + 1 < h {
            m = m.min((2.0 * d(i) - d(i - w) - d(i + w)).abs() / (4.0 * r));
        }
    }
    m
}

/// The reference training step: its outputs (mode rebuilt from pi0 / sigma)
/// through the GPU loss; total within 1e-4 relative of `train.loss`, and each
/// dout channel against `train.grad_output.*`.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn loss_matches_reference_step() {
    let Some(sd) = reference_file("reference/ddl/ddl_head_seed23.temple_view00.safetensors") else {
        return;
    };
    let g = gpu();
    let (h, w) = (128usize, 160usize);
    let n = h * w;
    let mut out = Vec::with_capacity(8 * n);
    for k in NAMES {
        out.extend(ref_tensor(&sd, &format!("train.output.{k}")));
    }
    let mode = chosen_mode(&out[5 * n..6 * n], &out[3 * n..4 * n], &out[4 * n..5 * n]);
    let ties = (0..n)
        .filter(|&i| out[5 * n + i] / out[3 * n + i] == (1.0 - out[5 * n + i]) / out[4 * n + i])
        .count();
    let chosen_ok = (0..n).all(|i| out[i] == if mode[i] == 1.0 { out[n + i] } else { out[2 * n + i] });
    out.extend(&mode);
    let gt = ref_tensor(&sd, "train.input.depth_gt");
    let mask = ref_tensor(&sd, "train.input.mask");
    let loss = ref_tensor(&sd, "train.loss")[0];
    println!(
        "reference: depth = the mode chosen by pi0 / sigma0 > pi1 / sigma1 on every pixel: {chosen_ok}; exact ties in the crop: {ties}"
    );
    assert!(chosen_ok);
    let cfg = LossConfig::default();
    let c = Case { b: 1, h, w, out, gt, mask };
    let run = record_case(&g, &cfg, &c);
    g.run(&run.list).unwrap(); // warm-up: the first submission of a pipeline is slow on lavapipe
    let t0 = std::time::Instant::now();
    g.run(&run.list).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let t = read_terms(&g, &run.terms).unwrap();
    let dout = run.dout.read(&g).unwrap();
    let rel = ((t.total - loss) / loss).abs();
    println!(
        "reference loss: total {:.4} vs train.loss {loss:.4} (relative {rel:.2e}, tolerance 1e-4); N = {}",
        t.total, t.count
    );
    println!(
        "terms (ours / reference print): depth {:.3} / 51.331, smoothness {:.3} / 0.114, edge {:.3} / 1.170, bimodal {:.3} / 5.728; GPU loss forward + gradient {:.2} ms on 1x{h}x{w} (second run)",
        t.depth,
        t.smooth,
        t.edge,
        t.bimodal,
        1e3 * secs
    );
    assert!(rel <= 1e-4);
    for (want, printed) in [(t.depth, 51.331), (t.smooth, 0.114), (t.edge, 1.170), (t.bimodal, 5.728)] {
        assert!(
            (want - printed).abs() <= 5e-4 * printed.max(1.0),
            "a term differs from the reference's print"
        );
    }
    let mut fails = Vec::new();
    for (k, name) in NAMES.iter().enumerate() {
        let want = ref_tensor(&sd, &format!("train.grad_output.{name}"));
        let got = &dout[k * n..(k + 1) * n];
        let big = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let share = share_within(got, &want, 1e-3 * big);
        let cos = cosine(got, &want);
        println!(
            "grad_output.{name}: {:.3} % within 1e-3 of its largest magnitude {big:.3e} (tolerance >= 99.5 %), cosine {cos:.7} (tolerance >= 0.9999)",
            100.0 * share
        );
        if share < 0.995 || cos < 0.9999 {
            fails.push(*name);
        }
    }
    // mu0 / mu1 hold the bimodal term only: folding the depth path in would not match
    let gd = ref_tensor(&sd, "train.grad_output.depth");
    let folded: Vec<f32> = (0..n).map(|i| dout[n + i] + if mode[i] == 1.0 { gd[i] } else { 0.0 }).collect();
    let cos_folded = cosine(&folded, &ref_tensor(&sd, "train.grad_output.mu0"));
    println!(
        "grad_output.mu0 against ours with the depth gradient folded in: cosine {cos_folded:.4} (D0 is a separate tensor in the reference)"
    );
    assert!(fails.is_empty(), "dout channels out of tolerance: {fails:?}");
    assert!(cos_folded < 0.999);
    // the CPU twin on the same data
    let (tc, dc) = loss_cpu(&cfg, &c.out, &c.gt, &c.mask, 1, h, w);
    println!(
        "CPU twin: total {:.4}, terms within {:.2e} of the GPU, dout within {:.2e} (tolerance 1e-5)",
        tc.total,
        terms_rel(&t, &tc),
        dout_rel(&dout, &dc, 1, n)
    );
    assert!(terms_rel(&t, &tc) <= 1e-5 && dout_rel(&dout, &dc, 1, n) <= 1e-5);
}
