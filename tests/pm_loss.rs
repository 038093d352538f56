//! The PatchMatch depth terms of the whole-network loss (src/train/pm_loss.rs,
//! issue 19 item 2): GPU against the CPU twin, the f64 twin against central
//! differences, two runs to the bit, bad shapes refused, and the whole loss of
//! the reference end-to-end step rebuilt from its own outputs.

mod common;

use std::sync::Arc;

use common::fdiff::{central, f64s, rel64};
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuBuffer};
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::train::loss::{LossConfig, LossMaps, read_terms, record_loss};
use ddlmvs::train::pm_loss::{StageDepth, pm_depth_loss_cpu, record_pm_depth_loss, whole_loss};

/// One output: depth, ground truth and mask, flat `[b, h, w]`.
struct Output {
    b: usize,
    h: usize,
    w: usize,
    depth: Vec<f32>,
    gt: Vec<f32>,
    mask: Vec<f32>,
}

/// Errors spread over both sides of the smooth-L1 threshold (1), a mask of
/// about `valid` of the pixels.
fn random_output(rng: &mut Rng, b: usize, h: usize, w: usize, valid: f32) -> Output {
    let n = b * h * w;
    let gt = rng.vec(n, 400.0, 900.0);
    let depth = gt.iter().map(|g| g + rng.range(-3.0, 3.0)).collect();
    let mask = (0..n).map(|_| if rng.next_f32() < valid { 1.0 } else { 0.0 }).collect();
    Output { b, h, w, depth, gt, mask }
}

/// The GPU maps of an output: gt and mask as channels of one buffer, the
/// gradient as channel 1 of three (views with offsets and strides).
struct OnGpu {
    depth: Fmap,
    gm: Fmap,
    dd: Fmap,
}

fn upload(g: &Gpu, o: &Output) -> OnGpu {
    let plane = o.h * o.w;
    let mut gm = Vec::new();
    for bi in 0..o.b {
        gm.extend_from_slice(&o.gt[bi * plane..][..plane]);
        gm.extend_from_slice(&o.mask[bi * plane..][..plane]);
    }
    OnGpu {
        depth: Fmap::upload(g, o.b, 1, o.h, o.w, &o.depth),
        gm: Fmap::upload(g, o.b, 2, o.h, o.w, &gm),
        dd: Fmap::new(g, o.b, 3, o.h, o.w),
    }
}

fn stage<'a>(depth: &'a Fmap, gt: &'a Fmap, mask: &'a Fmap, ddepth: &'a Fmap) -> StageDepth<'a> {
    StageDepth { depth, gt, mask, ddepth }
}

/// Records the terms of `outs`; returns the list, the terms buffer and the maps.
fn record(g: &Arc<Gpu>, cfg: &LossConfig, maps: &[OnGpu]) -> (CommandList, Arc<GpuBuffer>) {
    let views: Vec<(Fmap, Fmap, Fmap)> = maps
        .iter()
        .map(|m| (m.gm.channels(0..1), m.gm.channels(1..2), m.dd.channels(1..2)))
        .collect();
    let outputs: Vec<StageDepth> = maps
        .iter()
        .zip(&views)
        .map(|(m, (gt, mask, dd))| stage(&m.depth, gt, mask, dd))
        .collect();
    let terms = g.buffer(4 * outputs.len() as u64);
    let mut list = CommandList::new();
    record_pm_depth_loss(g, &mut list, cfg, &outputs, &terms).unwrap();
    (list, terms)
}

/// Five outputs of the reference's stage sizes divided by 4 (one not a whole
/// number of chunks, one with no valid pixel).
fn five_outputs(seed: u64) -> Vec<Output> {
    let mut rng = Rng::new(seed);
    vec![
        random_output(&mut rng, 2, 8, 10, 0.7),
        random_output(&mut rng, 2, 8, 10, 0.7),
        random_output(&mut rng, 2, 15, 20, 0.6),
        random_output(&mut rng, 2, 13, 17, 0.8),
        random_output(&mut rng, 2, 30, 40, 0.0),
    ]
}

#[test]
fn depth_terms_match_cpu_and_replay_to_the_bit() {
    let g = gpu();
    let cfg = LossConfig::default();
    let outs = five_outputs(5);
    let maps: Vec<OnGpu> = outs.iter().map(|o| upload(&g, o)).collect();
    let (list, terms) = record(&g, &cfg, &maps);
    let run = || {
        g.run(&list).unwrap();
        let t = g.read_range(&terms, 0, outs.len()).unwrap();
        let d: Vec<Vec<f32>> = maps.iter().map(|m| m.dd.channels(1..2).read(&g).unwrap()).collect();
        (t, d)
    };
    let (t1, d1) = run();
    let (t2, d2) = run();
    let same = t1.iter().zip(&t2).all(|(a, b)| a.to_bits() == b.to_bits())
        && d1
            .iter()
            .flatten()
            .zip(d2.iter().flatten())
            .all(|(a, b)| a.to_bits() == b.to_bits());
    let (mut worst_t, mut worst_d) = (0f32, 0f32);
    for (k, o) in outs.iter().enumerate() {
        let (mean, grad) = pm_depth_loss_cpu(cfg.huber_beta, cfg.w_depth, &o.depth, &o.gt, &o.mask);
        worst_t = worst_t.max((t1[k] - mean).abs() / mean.abs().max(1e-6));
        worst_d = worst_d.max(if grad.iter().all(|&v| v == 0.0) {
            max_diff(&d1[k], &grad).0
        } else {
            max_diff(&d1[k], &grad).1
        });
        println!(
            "output {k} [{}, {}, {}]: mean smooth-L1 GPU {:.6} / CPU {mean:.6}",
            o.b, o.h, o.w, t1[k]
        );
    }
    println!(
        "GPU vs CPU twin: terms {worst_t:.2e}, gradients {worst_d:.2e} (max relative, tolerance 1e-5); two runs the same bits: {same}"
    );
    assert!(worst_t <= 1e-5 && worst_d <= 1e-5);
    assert!(
        t1[4] == 0.0 && d1[4].iter().all(|&v| v == 0.0),
        "an output without valid pixels gives 0, not NaN"
    );
    assert!(same);
}

#[test]
fn depth_term_gradient_matches_central_differences() {
    let mut rng = Rng::new(9);
    let o = random_output(&mut rng, 2, 6, 7, 0.7);
    let (d, gt, mask) = (f64s(&o.depth), f64s(&o.gt), f64s(&o.mask));
    let (beta, weight) = (1.0f64, 2.0f64);
    let f = |x: &[f64]| weight * pm_depth_loss_cpu(beta, weight, x, &gt, &mask).0;
    let (_, grad) = pm_depth_loss_cpu(beta, weight, &d, &gt, &mask);
    // no error within 1e-4 of the threshold, where the second derivative jumps
    let kink = d
        .iter()
        .zip(&gt)
        .map(|(a, b)| ((a - b).abs() - beta).abs())
        .fold(f64::MAX, f64::min);
    let fd = central(&d, 1e-6, &f);
    let rel = rel64(&grad, &fd);
    println!("f64 twin vs central differences (eps 1e-6): {rel:.2e} (tolerance 1e-6); nearest error to the threshold {kink:.1e}");
    assert!(kink > 1e-4 && rel <= 1e-6);
    let (_, g32) = pm_depth_loss_cpu(1.0f32, 2.0f32, &o.depth, &o.gt, &o.mask);
    let rel32 = rel64(&f64s(&g32), &grad);
    println!("f32 vs f64 twin: {rel32:.2e} (tolerance 1e-5)");
    assert!(rel32 <= 1e-5);
}

#[test]
fn bad_shapes_are_refused() {
    let g = gpu();
    let cfg = LossConfig::default();
    let mut rng = Rng::new(3);
    let o = random_output(&mut rng, 2, 8, 10, 0.7);
    let m = upload(&g, &o);
    let small = Fmap::new(&g, 2, 1, 8, 9);
    let (gt, mask) = (m.gm.channels(0..1), m.gm.channels(1..2));
    let terms = g.buffer(4);
    let mut list = CommandList::new();
    let bad = [stage(&m.depth, &gt, &mask, &small)];
    let e = record_pm_depth_loss(&g, &mut list, &cfg, &bad, &terms).unwrap_err().to_string();
    println!("a gradient map of another size: {e}");
    assert!(e.contains("ddepth") && e.contains("[2, 1, 8, 10]"));
    let alias = [stage(&m.depth, &gt, &mask, &gt)];
    let e = record_pm_depth_loss(&g, &mut list, &cfg, &alias, &terms).unwrap_err().to_string();
    println!("a gradient sharing the ground truth's buffer: {e}");
    assert!(e.contains("shares a buffer"));
    // buffers are rounded up to a size class: one output more than it holds
    let dd = m.dd.channels(0..1);
    let too_many: Vec<StageDepth> = (0..=terms.size as usize / 4).map(|_| stage(&m.depth, &gt, &mask, &dd)).collect();
    let e = record_pm_depth_loss(&g, &mut list, &cfg, &too_many, &terms)
        .unwrap_err()
        .to_string();
    println!("a terms buffer too small: {e}");
    assert!(e.contains("terms buffer"));
}

/// The reference's five PatchMatch outputs, `(name, stage)`.
const PM_OUTPUTS: [(&str, usize); 5] = [
    ("patchmatch3.iter0", 3),
    ("patchmatch3.iter1", 3),
    ("patchmatch2.iter0", 2),
    ("patchmatch2.iter1", 2),
    ("patchmatch1.iter0", 1),
];

/// The head's mixture output `[B, 8, H, W]` (D0, Mu0, Mu1, sigma0, sigma1,
/// pi0, edge, mode) from the reference's `train.output.*`.
fn head_output(get: &dyn Fn(&str) -> Vec<f32>, b: usize, plane: usize) -> Vec<f32> {
    let maps: Vec<Vec<f32>> = ["depth", "mu0", "mu1", "sigma0", "sigma1", "pi", "edge"]
        .iter()
        .map(|k| get(&format!("train.output.{k}")))
        .collect();
    let mode = common::chosen_mode(&maps[5], &maps[3], &maps[4]);
    let mut out = Vec::with_capacity(b * 8 * plane);
    for bi in 0..b {
        for m in maps.iter().chain([&mode]) {
            out.extend_from_slice(&m[bi * plane..][..plane]);
        }
    }
    out
}

/// The whole loss of the reference end-to-end step from its own outputs and
/// ground truths: the head's terms plus the five PatchMatch terms, against
/// `train.loss` (issue 19: within 3e-4 relative) and the reference's printed
/// depth terms (115.916) and head terms.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn whole_loss_matches_the_reference_step() {
    let Some(sd) = common::reference_file("reference/ddl/ddl_full_train_seed23.safetensors") else {
        return;
    };
    let g = gpu();
    let get = |k: &str| common::ref_tensor(&sd, k);
    let cfg = LossConfig::default();
    let (b, h, w) = (2, 240, 320);
    let pm: Vec<Output> = PM_OUTPUTS
        .iter()
        .map(|(name, s)| Output {
            b,
            h: h >> s,
            w: w >> s,
            depth: get(&format!("train.output.{name}.depth")),
            gt: get(&format!("train.input.depth_gt.stage_{s}")),
            mask: get(&format!("train.input.mask.stage_{s}")),
        })
        .collect();
    let maps: Vec<OnGpu> = pm.iter().map(|o| upload(&g, o)).collect();
    let (mut list, terms) = record(&g, &cfg, &maps);
    let out = Fmap::upload(&g, b, 8, h, w, &head_output(&get, b, h * w));
    let gt0 = Fmap::upload(&g, b, 1, h, w, &get("train.input.depth_gt.stage_0"));
    let mask0 = Fmap::upload(&g, b, 1, h, w, &get("train.input.mask.stage_0"));
    let (head_terms, dout) = (g.buffer(32), Fmap::new(&g, b, 7, h, w));
    let lm = LossMaps {
        out: &out,
        gt: &gt0,
        mask: &mask0,
        terms: &head_terms,
        dout: &dout,
    };
    record_loss(&g, &mut list, "head loss", &cfg, &lm);
    g.run(&list).unwrap();
    let pm_terms = g.read_range(&terms, 0, 5).unwrap();
    let head = read_terms(&g, &head_terms).unwrap();
    let (total, depth) = whole_loss(&cfg, &head, &pm_terms);
    let want = get("train.loss")[0];
    let rel = ((total - want) / want).abs();
    println!(
        "PatchMatch terms (stage 3 x2, stage 2 x2, stage 1): {pm_terms:.4?}; refined depth {:.4}",
        head.depth
    );
    println!("whole loss {total:.4} vs train.loss {want:.4}: relative {rel:.2e} (tolerance 3e-4)");
    println!(
        "terms (ours / reference print): depth {depth:.3} / 115.916, edge {:.3} / 1.020, smoothness {:.4} / 0.0586, bimodal {:.3} / 5.558",
        head.edge, head.smooth, head.bimodal
    );
    assert!(rel <= 3e-4);
    for (got, printed, digits) in [
        (depth, 115.916f32, 1e-3f32),
        (head.edge, 1.020, 1e-3),
        (head.smooth, 0.0586, 1e-4),
        (head.bimodal, 5.558, 1e-3),
    ] {
        assert!(
            (got - printed).abs() <= digits,
            "a term differs from the reference's print: {got} vs {printed}"
        );
    }
}
