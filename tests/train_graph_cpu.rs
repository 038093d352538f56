//! The whole DDL-head training step on the GPU (`TrainGraph`) against its CPU
//! twin `train_step_cpu` on a random batch of two crops, the BatchNorm
//! statistics spanning the batch, and the CPU twin's gradients against f64
//! central differences of the same graph.

mod common;
use std::collections::BTreeMap;
use std::sync::OnceLock;

use common::{Rng, cosine, gpu, gradient_rule, max_diff};
use ddlmvs::tensor::HostTensor;
use ddlmvs::train::head::{HeadParams, OUTPUT_CHANNELS, TrainGraph};
use ddlmvs::train::head_cpu::{CpuStep, loss_f64, train_step_cpu};
use ddlmvs::train::init::{TensorRole, head_tensors, init_head};
use ddlmvs::train::loss::{LossConfig, LossTerms, read_terms};
use ddlmvs::train::step::StepInputs;

/// Crop size and batch of the comparison.
const B: usize = 2;
const H: usize = 32;
const W: usize = 48;
/// Seeds of the head and of the inputs. With these no ReLU or mode decision
/// falls differently between the GPU and the CPU twin (the test counts them).
const HEAD_SEED: u64 = 7;
const INPUT_SEED: u64 = 11;
/// The finite-difference case: a smaller batch of two (each f64 forward
/// costs about 0.1 s), and its seed (no f32 / f64 decision differs).
const FD_H: usize = 16;
const FD_W: usize = 24;
const FD_SEED: u64 = 107;

type Head = BTreeMap<String, HostTensor>;

/// A head from `init_head` with the BatchNorm running statistics randomised
/// (mean in [-0.3, 0.3), variance in [0.5, 2)).
fn random_head(seed: u64) -> Head {
    let mut rng = ddlmvs::train::rng::Rng::new(seed);
    let mut head: Head = init_head(&mut rng).into_vec().into_iter().collect();
    for (name, _, role) in head_tensors() {
        let t = head.get_mut(&name).unwrap();
        match role {
            TensorRole::RunningMean => t.data.iter_mut().for_each(|v| *v = rng.range_f32(-0.3, 0.3)),
            TensorRole::RunningVar => t.data.iter_mut().for_each(|v| *v = rng.range_f32(0.5, 2.0)),
            _ => {}
        }
    }
    head
}

/// A depth scene of one item in [dmin, dmin + R): a slanted plane with a
/// raised rectangle (two discontinuities of about 0.2 R each way), at
/// normalised pixel position (u, v) in [0, 1)².
fn scene(u: f32, v: f32, dmin: f32, r: f32, block: [f32; 4]) -> f32 {
    let inside = u >= block[0] && u < block[1] && v >= block[2] && v < block[3];
    dmin + r * (0.35 + 0.25 * u + 0.15 * v - if inside { 0.2 } else { 0.0 })
}

/// Two crops with different depth ranges: a textured image in [0, 1], the
/// stage-1 depth and the ground truth of the scene (the GT a little shifted
/// and noisy, so that the head has something to refine), and a mask with a
/// band of invalid pixels and scattered ones.
fn random_inputs(seed: u64, h: usize, w: usize) -> StepInputs {
    let mut rng = Rng::new(seed);
    let ranges = [(425.0f32, 510.0f32), (300.0, 400.0)];
    let blocks = [[0.3, 0.7, 0.25, 0.6], [0.1, 0.45, 0.5, 0.9]];
    let (mut image, mut depth, mut gt, mut mask, mut range) = (vec![], vec![], vec![], vec![], vec![]);
    for (bi, &(dmin, r)) in ranges.iter().enumerate() {
        let phase = rng.range(0.0, 6.0);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let t = 0.5 + 0.3 * ((x as f32 * 0.4 + y as f32 * 0.25 + c as f32 + phase).sin());
                    image.push((t + rng.range(-0.2, 0.2)).clamp(0.0, 1.0));
                }
            }
        }
        for y in 0..h / 2 {
            for x in 0..w / 2 {
                let (u, v) = ((x as f32 + 0.5) / (w / 2) as f32, (y as f32 + 0.5) / (h / 2) as f32);
                depth.push(scene(u, v, dmin, r, blocks[bi]) + rng.range(-0.01, 0.01) * r);
            }
        }
        let shifted = blocks[bi].map(|e| e + 0.03);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = ((x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32);
                gt.push(scene(u, v, dmin, r, shifted) + rng.range(-0.003, 0.003) * r);
                let band = (bi == 0 && y >= h - h / 5) || (bi == 1 && x < w / 12);
                mask.push(if band || rng.next_f32() < 0.08 { 0.0 } else { 1.0 });
            }
        }
        range.extend([dmin, r]);
    }
    StepInputs {
        batch: B,
        h,
        w,
        image,
        depth,
        depth_gt: gt,
        mask,
        range,
        batched: true,
    }
}

/// Item `i` of a batch, alone.
fn item(s: &StepInputs, i: usize) -> StepInputs {
    let take = |v: &[f32], per: usize| v[i * per..(i + 1) * per].to_vec();
    let n = s.h * s.w;
    StepInputs {
        batch: 1,
        h: s.h,
        w: s.w,
        image: take(&s.image, 3 * n),
        depth: take(&s.depth, n / 4),
        depth_gt: take(&s.depth_gt, n),
        mask: take(&s.mask, n),
        range: take(&s.range, 2),
        batched: true,
    }
}

/// What the GPU step produced, read back.
struct GpuStep {
    terms: LossTerms,
    out: Vec<f32>,
    dout: Vec<f32>,
    grads: Vec<(String, HostTensor)>,
    /// Every tensor after the step (parameters unchanged, running statistics updated).
    tensors: Vec<(String, HostTensor)>,
    /// Per BatchNorm layer: its name and the post-ReLU activation.
    activations: Vec<(String, Vec<f32>)>,
}

fn gpu_step(head: &Head, i: &StepInputs) -> GpuStep {
    let g = gpu();
    let hp = HeadParams::upload(&g, head).unwrap();
    let graph = TrainGraph::record(&g, &hp, i.batch, i.h, i.w, &LossConfig::default(), true).unwrap();
    graph.write_inputs(&g, &i.image, &i.depth, &i.depth_gt, &i.mask, &i.range).unwrap();
    g.run(&graph.list).unwrap();
    GpuStep {
        terms: read_terms(&g, &graph.terms).unwrap(),
        out: graph.out.read(&g).unwrap(),
        dout: graph.dout.read(&g).unwrap(),
        grads: hp.download_grads(&g).unwrap(),
        tensors: hp.download(&g).unwrap(),
        activations: graph.activations.iter().map(|(n, _, y)| (n.clone(), y.read(&g).unwrap())).collect(),
    }
}

/// The case shared by the GPU comparisons: head, inputs, both steps, and
/// the seconds each step took.
struct Case {
    head: Head,
    inputs: StepInputs,
    cpu: CpuStep,
    gpu: GpuStep,
    secs: (f64, f64),
}

fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let (head, inputs) = (random_head(HEAD_SEED), random_inputs(INPUT_SEED, H, W));
        let t = std::time::Instant::now();
        let cpu = train_step_cpu(&head, &inputs);
        let tc = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let gpu = gpu_step(&head, &inputs);
        let tg = t.elapsed().as_secs_f64();
        Case {
            head,
            inputs,
            cpu,
            gpu,
            secs: (tc, tg),
        }
    })
}

/// Channel `k` of a `[B, C, H, W]` array, all items concatenated.
fn channel(v: &[f32], c: usize, k: usize) -> Vec<f32> {
    let n = H * W;
    (0..B).flat_map(|bi| v[(bi * c + k) * n..][..n].to_vec()).collect()
}

/// The ReLU decisions of every layer that fall differently on the GPU and
/// the CPU (y > 0 on one side only), printed per layer with the number of
/// near ties (|z| < 1e-5); returns the totals (disagreements, near ties).
fn relu_disagreements(c: &Case) -> (usize, usize) {
    let ties: BTreeMap<String, usize> = c.cpu.near_ties(&c.head, 1e-5).into_iter().collect();
    let mut total = 0;
    for (layer, (name, y)) in c.cpu.layers.iter().zip(&c.gpu.activations) {
        assert_eq!(&layer.name, name, "the CPU twin's layers are not in the GPU graph's order");
        let differ = layer.y.iter().zip(y).filter(|(a, b)| (**a > 0.0) != (**b > 0.0)).count();
        println!(
            "  {name}: {} activations, {} near ties (|z| < 1e-5), {differ} decisions differ",
            y.len(),
            ties[name]
        );
        total += differ;
    }
    (total, ties.values().sum())
}

/// Check 1: GPU `TrainGraph` against `train_step_cpu` on a batch of two crops
/// (32x48, depth ranges 425..935 and 300..700): the loss terms, the eight
/// mixture output channels, the seven channels of d loss / d output and
/// every parameter gradient, each under the rule of [`rule_ok`].
///
/// A ReLU decision whose pre-activation lies within float noise of 0 can
/// fall differently in two float implementations and then moves every
/// gradient below it. The test counts the near ties (|z| < 1e-5) and the
/// decisions that actually differ (ReLU and mode); the seeds ([`HEAD_SEED`],
/// [`INPUT_SEED`]) are chosen so that none differs (it asserts so; 4 of the
/// 282,624 ReLU inputs are near ties), not loosening the rule.
#[test]
fn gpu_training_step_matches_cpu_twin_at_batch_2() {
    let c = case();
    println!(
        "CPU twin step {:.2} s, GPU step (lavapipe, with recording and compilation) {:.2} s",
        c.secs.0, c.secs.1
    );
    let mut fails = Vec::new();
    let mut check = |name: &str, got: &[f32], want: &[f32]| {
        if !gradient_rule(name, got, want, "cpu") {
            fails.push(name.to_string());
        }
    };
    let (g, k) = (&c.gpu.terms, &c.cpu.terms);
    for (name, got, want) in [
        ("total", g.total, k.total),
        ("depth", g.depth, k.depth),
        ("smooth", g.smooth, k.smooth),
        ("edge", g.edge, k.edge),
        ("bimodal", g.bimodal, k.bimodal),
        ("count", g.count, k.count),
    ] {
        println!(
            "loss {name}: gpu {got:.6}, cpu {want:.6}, relative difference {:.2e}",
            ((got - want) / want).abs()
        );
        check(&format!("loss.{name}"), &[got], &[want]);
    }
    let names: Vec<&str> = OUTPUT_CHANNELS.iter().copied().chain(["mode_mask"]).collect();
    for (ki, name) in names.iter().enumerate() {
        check(&format!("output.{name}"), &channel(&c.gpu.out, 8, ki), &channel(&c.cpu.out, 8, ki));
    }
    let modes_differ = c
        .gpu
        .out
        .iter()
        .zip(&c.cpu.out)
        .enumerate()
        .filter(|(i, (a, b))| i / (H * W) % 8 == 7 && a != b)
        .count();
    println!("mode decisions differing: {modes_differ} of {}", B * H * W);
    for (ki, name) in OUTPUT_CHANNELS.iter().enumerate() {
        check(
            &format!("grad_output.{name}"),
            &channel(&c.gpu.dout, 7, ki),
            &channel(&c.cpu.dout, 7, ki),
        );
    }
    let learnable = head_tensors().iter().filter(|(_, _, r)| r.is_learnable()).count();
    assert_eq!(c.cpu.grads.len(), learnable, "the CPU twin must produce every parameter gradient");
    assert_eq!(c.gpu.grads.len(), learnable, "the GPU graph must produce every parameter gradient");
    let mut worst = 1f64;
    for (name, t) in &c.gpu.grads {
        let want = &c.cpu.grads[name];
        assert_eq!(t.shape, want.shape, "{name}: gradient shapes differ");
        worst = worst.min(cosine(&t.data, &want.data));
        check(&format!("grad.{name}"), &t.data, &want.data);
    }
    println!("{learnable} parameter gradients compared; lowest cosine {worst:.8}");
    let (differ, ties) = relu_disagreements(c);
    let all: usize = c.cpu.layers.iter().map(|l| l.y.len()).sum();
    println!("ReLU decisions: {all}, of which {ties} near ties (|z| < 1e-5); differing between GPU and CPU: {differ}");
    assert!(
        fails.is_empty(),
        "out of tolerance: {fails:?} (ReLU decisions differing: {differ}, mode decisions differing: {modes_differ})"
    );
    assert_eq!(
        differ + modes_differ,
        0,
        "decisions fall differently with these seeds: choose others"
    );
}

/// Largest |a - b| relative to max |b|.
fn rel_diff(a: &[f32], b: &[f32]) -> f64 {
    max_diff(a, b).1 as f64
}

/// Check 2: BatchNorm statistics span the batch: every layer's batch mean and
/// variance on the batch of two differ from those of either item alone; for
/// the two first layers (conv0 on the image, conv1 on the depth, whose
/// inputs do not depend on the other item) they are exactly the pooled ones,
/// `mean = (m0 + m1) / 2`, `var = (v0 + v1) / 2 + ((m0 - m1) / 2)²`
/// (tolerance 1e-5 of the largest value). And the GPU's running statistics
/// after the step equal the CPU twin's: max |gpu - cpu| <= 1e-5 of the
/// tensor's largest |cpu| value (relative to the tensor, not per element: a
/// running mean `0.9 r + 0.1 mean` can land near 0, e.g. 1.6e-4, where the
/// one-ulp difference of its O(0.1) terms is 4e-5 of the element itself).
#[test]
fn batchnorm_statistics_span_the_batch_and_running_stats_match() {
    let c = case();
    let alone: Vec<CpuStep> = (0..B).map(|i| train_step_cpu(&c.head, &item(&c.inputs, i))).collect();
    let mut least = f64::INFINITY;
    for (li, l) in c.cpu.layers.iter().enumerate() {
        let (l0, l1) = (&alone[0].layers[li], &alone[1].layers[li]);
        let d = [
            rel_diff(&l.mean, &l0.mean),
            rel_diff(&l.mean, &l1.mean),
            rel_diff(&l.var, &l0.var),
            rel_diff(&l.var, &l1.var),
        ];
        let smallest = d.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "{}: batch-of-2 statistics vs item 0 / item 1 alone: mean differs by {:.3e} / {:.3e}, var by {:.3e} / {:.3e} (of max)",
            l.name, d[0], d[1], d[2], d[3]
        );
        least = least.min(smallest);
        assert!(smallest > 1e-3, "{}: the batch statistics equal those of one item alone", l.name);
        if li < 2 {
            let pooled_mean: Vec<f32> = l0.mean.iter().zip(&l1.mean).map(|(a, b)| (a + b) / 2.0).collect();
            let pooled_var: Vec<f32> = (0..l.var.len())
                .map(|k| (l0.var[k] + l1.var[k]) / 2.0 + ((l0.mean[k] - l1.mean[k]) / 2.0).powi(2))
                .collect();
            let (em, ev) = (rel_diff(&pooled_mean, &l.mean), rel_diff(&pooled_var, &l.var));
            println!(
                "  {}: pooled statistics of the two items vs the batch's: mean {em:.2e}, var {ev:.2e} of max (tolerance 1e-5)",
                l.name
            );
            assert!(
                em <= 1e-5 && ev <= 1e-5,
                "{}: batch statistics are not the pooled statistics of the two items",
                l.name
            );
        }
    }
    println!("smallest difference from a single item's statistics: {least:.3e} (required > 1e-3)");
    let mut worst = 0f64;
    let mut compared = 0;
    for (name, t) in &c.gpu.tensors {
        if let Some(want) = c.cpu.running.get(name) {
            let (abs, rel) = max_diff(&t.data, &want.data);
            worst = worst.max(rel as f64);
            compared += 1;
            assert!(
                rel <= 1e-5,
                "{name}: GPU running statistics differ from the CPU's by {abs:.3e} ({rel:.3e} of the largest value)"
            );
        } else {
            let before = &c.head[name];
            assert_eq!(t.data, before.data, "{name}: a learnable tensor changed in the step");
        }
    }
    assert_eq!(compared, c.cpu.running.len(), "every running statistic must be compared");
    println!(
        "{compared} running-statistics tensors: GPU vs CPU largest difference {worst:.3e} of the tensor's largest value (tolerance 1e-5)"
    );
}

/// The element of `name` with the largest |gradient| and another one chosen at random.
fn probes(step: &CpuStep, name: &str, rng: &mut Rng) -> [usize; 2] {
    let g = &step.grads[name].data;
    let big = (0..g.len()).max_by(|&a, &b| g[a].abs().partial_cmp(&g[b].abs()).unwrap()).unwrap();
    let other = (big + 1 + (rng.next_f32() * (g.len() - 1) as f32) as usize) % g.len();
    [big, other]
}

/// Check 3: `train_step_cpu`'s gradient of the total loss against central
/// differences of the same graph in f64 (`loss_f64`) on a batch of two
/// 16x24 crops, for two elements
/// (the largest gradient and a random one) of parameters from every part of
/// the head. The perturbed parameter is the f32 value w ± h (h = 1e-4
/// max(|w|, 0.1), the step taken as the difference of the two f32 values);
/// where a ReLU or mode decision differs between w + h and w - h (a kink or
/// a jump of the loss inside the interval) h is divided by 4, up to 4 times.
/// The f64 difference quotient is then exact to about 1e-7 relative
/// (truncation O(h²), rounding 1e-16 / h), so the residual is the f32
/// arithmetic of the twin (f64 sums, but f32 maps between the layers and
/// BatchNorm's f32 backward), measured at up to ~2e-5 relative on these
/// probes: tolerance |fd - g| <= 5e-4 |fd| + 2e-5 max|g of the tensor| (the
/// second part for elements whose gradient cancels to a small value). A
/// wrong factor, a wrong channel order or a missing path is off by far more.
#[test]
fn cpu_step_gradients_match_f64_finite_differences() {
    let (head, inputs) = (random_head(FD_SEED), random_inputs(FD_SEED, FD_H, FD_W));
    let cfg = LossConfig::default();
    let t0 = std::time::Instant::now();
    let step = train_step_cpu(&head, &inputs);
    let base = loss_f64(&head, &inputs, &cfg);
    println!("total loss: f32 twin {:.6}, f64 forward {:.6}", step.terms.total, base.terms[0]);
    let f32_decisions: Vec<bool> = step
        .layers
        .iter()
        .flat_map(|l| l.y.iter().map(|&v| v > 0.0))
        .chain(step.out.chunks(FD_H * FD_W).skip(7).step_by(8).flatten().map(|&v| v > 0.5))
        .collect();
    let differ = f32_decisions.iter().zip(&base.decisions).filter(|(a, b)| a != b).count();
    println!(
        "ReLU / mode decisions of the f32 twin differing from the f64 forward: {differ} of {}",
        base.decisions.len()
    );
    assert_eq!(
        differ, 0,
        "a decision of the f32 forward differs from the f64 one: choose other seeds"
    );
    let names = [
        "conv0.conv.weight",
        "conv1.conv.weight",
        "conv2.bn.weight",
        "deconv.weight",
        "bn.bias",
        "mlpconv0.conv.weight",
        "mlpconv1.bn.weight",
        "mlpconv3.conv.weight",
        "mlpconv5.bn.bias",
        "mlpconv6.conv.weight",
        "mlpdeconv6.weight",
        "bn32.weight",
        "mlpdeconv3.weight",
        "bn16.bias",
        "mlpconvOut.weight",
        "mlpconvOut.bias",
    ];
    let mut rng = Rng::new(5);
    let mut worst = 0f64;
    for short in names {
        let name = format!("upsample_net.{short}");
        let g = &step.grads[&name].data;
        let gmax = g.iter().fold(0f32, |a, v| a.max(v.abs())) as f64;
        for idx in probes(&step, &name, &mut rng) {
            let w0 = head[&name].data[idx];
            let mut h = 1e-4 * w0.abs().max(0.1);
            let mut tries = 0;
            let (fd, used) = loop {
                let (wp, wm) = (w0 + h, w0 - h);
                let eval = |v: f32| {
                    let mut hd = head.clone();
                    hd.get_mut(&name).unwrap().data[idx] = v;
                    loss_f64(&hd, &inputs, &cfg)
                };
                let (lp, lm) = (eval(wp), eval(wm));
                if lp.decisions == lm.decisions || tries == 4 {
                    assert!(
                        lp.decisions == lm.decisions,
                        "{name}[{idx}]: a decision changes within ±{h:.1e} even after 4 reductions"
                    );
                    break ((lp.terms[0] - lm.terms[0]) / (wp as f64 - wm as f64), h);
                }
                h /= 4.0;
                tries += 1;
            };
            let an = g[idx] as f64;
            let err = (fd - an).abs();
            let tol = 5e-4 * fd.abs() + 2e-5 * gmax;
            worst = worst.max(err / tol);
            println!(
                "{short}[{idx}]: analytic {an:.6e}, f64 central difference {fd:.6e} (h {used:.1e}): |diff| {err:.2e}, {:.2e} relative; tolerance {tol:.2e}",
                err / fd.abs().max(1e-30)
            );
            assert!(err <= tol, "{name}[{idx}]: gradient {an} vs finite difference {fd}");
        }
    }
    println!(
        "{} probes; largest |diff| / tolerance {worst:.3}; {:.1} s",
        2 * names.len(),
        t0.elapsed().as_secs_f64()
    );
}
