//! The PatchMatch MLP blocks in training mode (issue 19, docs/training-full.md;
//! src/nn/mlp_train.rs): GPU forward and backward against the CPU twin (f32),
//! the f64 twin against central differences, the f32 twin against the f64
//! one, two GPU runs to the bit, the running statistics against the twin, and
//! refused shapes. Small random volumes; every figure is printed with its
//! tolerance.

mod common;

use std::sync::Arc;

use common::fdiff::{central, dot, f64s, rel64};
use common::train_layers::{self, bits, learnable_part, running_part, update_running};
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuBuffer};
use ddlmvs::nn::fmap::{Fmap, ParamSlice};
use ddlmvs::nn::mlp_train::*;

/// One call: the block and its volume `[b, G, d, h, w]`.
#[derive(Clone, Copy)]
struct Case {
    block: MlpBlock,
    b: usize,
    d: usize,
    h: usize,
    w: usize,
    seed: u64,
}

impl Case {
    fn voxels(&self) -> usize {
        self.d * self.h * self.w
    }
    fn x_len(&self) -> usize {
        self.b * self.block.groups * self.voxels()
    }
}

const SIMILARITY: Case = Case {
    block: MlpBlock {
        kind: MlpKind::Similarity,
        groups: 8,
    },
    b: 2,
    d: 5,
    h: 4,
    w: 8,
    seed: 1,
};
const FEATURE_WEIGHT: Case = Case {
    block: MlpBlock {
        kind: MlpKind::FeatureWeight,
        groups: 8,
    },
    b: 2,
    d: 9,
    h: 3,
    w: 5,
    seed: 2,
};
const PIXEL_WISE: Case = Case {
    block: MlpBlock {
        kind: MlpKind::PixelWise,
        groups: 4,
    },
    b: 2,
    d: 6,
    h: 3,
    w: 4,
    seed: 3,
};

/// Every parameter tensor packed ([`MlpBlock::tensors`]' layout), with values of its kind.
fn random_params(rng: &mut Rng, block: &MlpBlock) -> Vec<f32> {
    train_layers::random_params(rng, &block.tensors())
}

/// The learnable part of a packed parameter vector, as the twin takes it.
fn learnable(block: &MlpBlock, flat: &[f32]) -> MlpHost<f32> {
    MlpHost::from_flat(block, &learnable_part(&block.tensors(), flat))
}

/// (running mean, running var) of each BatchNorm layer in a packed parameter vector.
fn running(block: &MlpBlock, flat: &[f32]) -> Vec<Vec<f32>> {
    running_part(&block.tensors(), flat)
}

/// The twin's running statistics after `calls` forwards of the same input.
fn running_cpu(c: &Case, flat: &[f32], tape: &MlpHostTape<f32>, calls: usize) -> Vec<Vec<f32>> {
    let mut stats = running(&c.block, flat);
    let layers: Vec<(&[f32], &[f32], usize)> = tape.nodes.iter().map(|n| (&n.mean[..], &n.var[..], c.b * c.voxels())).collect();
    for _ in 0..calls {
        update_running(&mut stats, &layers);
    }
    stats
}

/// The device side of a case: x inside a larger buffer (from element `x_off`),
/// packed parameters and gradients, dout, dx.
struct Device {
    x: Fmap,
    params_buf: Arc<GpuBuffer>,
    grads_buf: Arc<GpuBuffer>,
    params: MlpParams,
    grads: MlpGrads,
    dout: Fmap,
    dx: Fmap,
}

fn device(g: &Gpu, c: &Case, (x, flat, dout): (&[f32], &[f32], &[f32]), x_off: usize) -> Device {
    let (b, gr, d, h, w) = (c.b, c.block.groups, c.d, c.h, c.w);
    let mut host = vec![-7.0f32; x_off + x.len() + 9];
    host[x_off..x_off + x.len()].copy_from_slice(x);
    let xbuf = g.upload(&[host.len()], &host).buffer;
    let params_buf = g.upload(&[flat.len()], flat).buffer;
    let nlearn: usize = c.block.learnable().iter().map(|t| t.len).sum();
    let grads_buf = g.tensor(&[nlearn]).buffer;
    Device {
        x: volume_map(&xbuf, x_off, [b, gr, d, h, w]),
        params: MlpParams::packed(&c.block, &params_buf, 0),
        grads: MlpGrads::packed(&c.block, &grads_buf, 0),
        params_buf,
        grads_buf,
        dout: Fmap::upload(g, b, 1, d * h, w, dout),
        dx: Fmap::new(g, b, gr, d * h, w),
    }
}

/// The forward of the case's MLP on `x` with `params`.
fn forward<'a>(c: &Case, x: &'a Fmap, params: &'a MlpParams, update_running: bool) -> MlpForward<'a> {
    MlpForward {
        block: c.block,
        x,
        params,
        update_running,
    }
}

/// Forward (running statistics updated) and backward in one list.
fn record(g: &Gpu, c: &Case, dev: &Device, accumulate: bool) -> (CommandList, MlpTape) {
    let mut list = CommandList::new();
    let fwd = forward(c, &dev.x, &dev.params, true);
    let tape = record_mlp_forward(g, &mut list, &fwd).expect("record forward");
    let bwd = MlpBackward {
        tape: &tape,
        dout: &dev.dout,
        params: &dev.params,
        grads: &dev.grads,
        dx: Some(&dev.dx),
        accumulate,
    };
    record_mlp_backward(g, &mut list, &bwd).expect("record backward");
    (list, tape)
}

/// What one run gives back: output, dx, gradients (packed), parameters (packed).
fn outputs(g: &Gpu, c: &Case, dev: &Device, tape: &MlpTape) -> [Vec<f32>; 4] {
    let len = |ts: Vec<MlpTensor>| ts.iter().map(|t| t.len).sum::<usize>();
    let grads = g.read_range(&dev.grads_buf, 0, len(c.block.learnable())).unwrap();
    let params = g.read_range(&dev.params_buf, 0, len(c.block.tensors())).unwrap();
    [tape.out.read(g).unwrap(), dev.dx.read(g).unwrap(), grads, params]
}

/// Case `c`'s random inputs on the device, at offset 0.
fn random_device(g: &Gpu, c: &Case) -> Device {
    let (x, flat, dout) = inputs(c);
    device(g, c, (&x, &flat, &dout), 0)
}

fn inputs(c: &Case) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(c.seed);
    let x = rng.vec(c.x_len(), -1.0, 1.0);
    let flat = random_params(&mut rng, &c.block);
    let dout = rng.vec(c.b * c.voxels(), -1.0, 1.0);
    (x, flat, dout)
}

/// Writes `data` at the start of `buf`.
fn write(g: &Gpu, buf: &Arc<GpuBuffer>, data: &[f32]) {
    let t = ddlmvs::gpu::GpuTensor {
        buffer: buf.clone(),
        shape: vec![data.len()],
    };
    g.write(&t, data);
}

/// GPU forward + backward against the twin, and a second run (parameters
/// and, when dx is accumulated into, dx restored) to the bit.
fn gpu_case(c: Case, x_off: usize, accumulate: bool) {
    let g = gpu();
    let t0 = std::time::Instant::now();
    let (x, flat, dout) = inputs(&c);
    let dev = device(&g, &c, (&x, &flat, &dout), x_off);
    let prior = if accumulate {
        Rng::new(c.seed + 100).vec(c.x_len(), -1.0, 1.0)
    } else {
        vec![0.0; c.x_len()]
    };
    let (list, tape) = record(&g, &c, &dev, accumulate);
    write(&g, &dev.dx.buf, &prior);
    g.run(&list).expect("run");
    let first = outputs(&g, &c, &dev, &tape);
    write(&g, &dev.params_buf, &flat);
    write(&g, &dev.dx.buf, &prior);
    g.run(&list).expect("run again");
    let second = outputs(&g, &c, &dev, &tape);
    let same = first.iter().zip(&second).all(|(a, b)| bits(a) == bits(b));

    let host = learnable(&c.block, &flat);
    let ht = mlp_forward_t(&c.block, &host, &x, c.b, c.voxels());
    let (hdx, hgrads) = mlp_backward_t(&c.block, &host, &ht, &dout);
    let hdx: Vec<f32> = hdx.iter().zip(&prior).map(|(d, p)| d + p).collect();
    let [out, dx, grads, params] = &first;
    let (ro, rdx, rg) = (max_diff(out, &ht.out).1, max_diff(dx, &hdx).1, max_diff(grads, &hgrads.flat()).1);
    let want_running: Vec<f32> = running_cpu(&c, &flat, &ht, 1).concat();
    let rr = max_diff(&running(&c.block, params).concat(), &want_running).1;
    let k = c.block.kind;
    println!(
        "{k:?} (x at element {x_off}, dx accumulated: {accumulate}): rel. max |gpu - cpu| out {ro:.2e} (tol 1e-5), dx {rdx:.2e}, gradients {rg:.2e} (tol 1e-5), running statistics {rr:.2e} (tol 1e-5)"
    );
    println!(
        "{k:?}: same bits twice (output, dx, gradients, running statistics): {same}; {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    assert!(same, "two runs differ");
    assert!(ro <= 1e-5 && rr <= 1e-5, "forward mismatch");
    assert!(rdx <= 1e-5 && rg <= 1e-5, "backward mismatch");
}

#[test]
fn similarity_net_train_matches_cpu_twin() {
    gpu_case(SIMILARITY, 12, false);
}

#[test]
fn feature_weight_net_train_matches_cpu_twin() {
    gpu_case(FEATURE_WEIGHT, 3, false);
}

#[test]
fn pixel_wise_net_train_matches_cpu_twin() {
    gpu_case(PIXEL_WISE, 0, true);
}

// ---- the twin against central differences ----------------------------------------------

/// L = Σ r · out of the f64 twin, from x and the packed learnable parameters.
fn loss(c: &Case, x: &[f64], theta: &[f64], r: &[f64]) -> f64 {
    let host = MlpHost::from_flat(&c.block, theta);
    dot(r, &mlp_forward_t(&c.block, &host, x, c.b, c.voxels()).out)
}

fn differences_case(c: Case) {
    let t0 = std::time::Instant::now();
    let (x, flat, dout) = inputs(&c);
    let theta32 = learnable(&c.block, &flat).flat();
    let (x64, theta, r) = (f64s(&x), f64s(&theta32), f64s(&dout));
    let host = MlpHost::from_flat(&c.block, &theta);
    let tape = mlp_forward_t(&c.block, &host, &x64, c.b, c.voxels());
    let (dx, grads) = mlp_backward_t(&c.block, &host, &tape, &r);
    let fx = central(&x64, 1e-6, &|v| loss(&c, v, &theta, &r));
    let ft = central(&theta, 1e-6, &|v| loss(&c, &x64, v, &r));
    let ex = rel64(&dx, &fx);
    let k = c.block.kind;
    let mut at = 0;
    let mut worst = ex;
    for t in c.block.learnable() {
        let e = rel64(&grads.flat()[at..at + t.len], &ft[at..at + t.len]);
        println!("{k:?}: f64 twin vs central differences d {}: {e:.2e} (tol 1e-6)", t.name);
        worst = worst.max(e);
        at += t.len;
    }
    // the f32 twin against the f64 one
    let host32 = learnable(&c.block, &flat);
    let tape32 = mlp_forward_t(&c.block, &host32, &x, c.b, c.voxels());
    let (dx32, g32) = mlp_backward_t(&c.block, &host32, &tape32, &dout);
    let narrow = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let (sx, sg) = (max_diff(&dx32, &narrow(&dx)).1, max_diff(&g32.flat(), &narrow(&grads.flat())).1);
    println!(
        "{k:?}: f64 twin vs central differences dx {ex:.2e} (tol 1e-6); f32 vs f64 twin dx {sx:.2e}, gradients {sg:.2e} (tol 1e-5); {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    assert!(worst <= 1e-6, "f64 twin vs central differences");
    assert!(sx <= 1e-5 && sg <= 1e-5, "f32 vs f64 twin");
}

#[test]
fn mlp_twins_match_central_differences() {
    for c in [SIMILARITY, FEATURE_WEIGHT, PIXEL_WISE] {
        differences_case(c);
    }
}

// ---- running statistics ----------------------------------------------------------------------

/// Two forward calls update the running statistics twice (one BatchNorm call
/// each, momentum 0.1, unbiased variance), as the twin says; a call without
/// the update leaves them to the bit.
#[test]
fn mlp_running_statistics_follow_each_call() {
    let g = gpu();
    let c = SIMILARITY;
    let (x, flat, dout) = inputs(&c);
    let dev = device(&g, &c, (&x, &flat, &dout), 0);
    let rec = |update_running| {
        let mut list = CommandList::new();
        let fwd = forward(&c, &dev.x, &dev.params, update_running);
        record_mlp_forward(&g, &mut list, &fwd).expect("record forward");
        g.run(&list).expect("run");
        g.read_range(&dev.params_buf, 0, flat.len()).unwrap()
    };
    let once = rec(true);
    let twice = rec(true);
    let frozen = rec(false);
    let host = learnable(&c.block, &flat);
    let ht = mlp_forward_t(&c.block, &host, &x, c.b, c.voxels());
    let r1 = max_diff(&running(&c.block, &once).concat(), &running_cpu(&c, &flat, &ht, 1).concat()).1;
    let r2 = max_diff(&running(&c.block, &twice).concat(), &running_cpu(&c, &flat, &ht, 2).concat()).1;
    println!(
        "running statistics after one call {r1:.2e}, after two {r2:.2e} (tol 1e-5); unchanged without update: {}",
        bits(&frozen) == bits(&twice)
    );
    assert!(r1 <= 1e-5 && r2 <= 1e-5, "running statistics");
    assert_eq!(bits(&frozen), bits(&twice), "a forward without update changed the parameters");
}

// ---- refusals --------------------------------------------------------------------------------

#[test]
fn mlp_refuses_bad_shapes() {
    let (g, c) = (gpu(), PIXEL_WISE);
    let dev = random_device(&g, &c);
    let mut list = CommandList::new();
    let wrong_groups = volume_map(&dev.x.buf, 0, [c.b, c.block.groups - 1, c.d, c.h, c.w]);
    let single = volume_map(&dev.x.buf, 0, [1, c.block.groups, 1, 1, 1]);
    let past_end = Fmap {
        offset: (dev.x.buf.size / 4) as usize - 8,
        ..dev.x.clone()
    };
    let short = MlpParams::new(&c.block, |_, len| ParamSlice::new(dev.params_buf.clone(), 0, len.saturating_sub(1)));
    let cases: [(&str, &Fmap, &MlpParams); 4] = [
        ("G - 1 channels", &wrong_groups, &dev.params),
        ("one voxel", &single, &dev.params),
        ("a view past its buffer", &past_end, &dev.params),
        ("short parameter slices", &dev.x, &short),
    ];
    for (what, x, params) in cases {
        let a = forward(&c, x, params, true);
        let e = record_mlp_forward(&g, &mut list, &a)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        println!("forward refuses {what}: {e}");
    }
    let a = forward(&c, &dev.x, &dev.params, true);
    let tape = record_mlp_forward(&g, &mut list, &a).expect("a good forward");
    let wrong_dout = Fmap::new(&g, c.b, 1, c.d, c.h * c.w);
    let wrong_dx = Fmap::new(&g, c.b, c.block.groups + 1, c.d * c.h, c.w);
    for (what, dout, dx) in [
        ("dout of another shape", &wrong_dout, &dev.dx),
        ("dx of G + 1 channels", &dev.dout, &wrong_dx),
    ] {
        let b = MlpBackward {
            tape: &tape,
            dout,
            params: &dev.params,
            grads: &dev.grads,
            dx: Some(dx),
            accumulate: false,
        };
        let e = record_mlp_backward(&g, &mut list, &b)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        println!("backward refuses {what}: {e}");
    }
}
