//! FeatureNet in training mode (issue 19, docs/training-full.md;
//! src/nn/featurenet_train.rs): the GPU forward (train-mode BatchNorm,
//! running statistics updated once per call) and backward from the three
//! feature maps against the f32 CPU twin, the f64 twin against central
//! differences, two GPU runs to the bit, and refused inputs. Random
//! parameters of the real layer widths from a fixed seed; every figure is
//! printed with its tolerance.

mod common;

use std::sync::Arc;

use common::fdiff::{central, dot, f64s};
use common::train_layers::{bits, learnable_part, random_params, running_part, update_running};
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuBuffer};
use ddlmvs::nn::featurenet_train::*;
use ddlmvs::nn::fmap::{Fmap, ParamSlice};
use ddlmvs::nn::mlp_train::{MlpHost, bn_relu_t};
use ddlmvs::nn::reduce::ReduceRows;

/// A batch of `b` images of `h` x `w` and its random inputs.
struct Case {
    b: usize,
    h: usize,
    w: usize,
    image: Vec<f32>,
    /// Every tensor of [`tensors`], packed.
    flat: Vec<f32>,
    /// dL/dF_s of stages 1, 2, 3.
    dout: [Vec<f32>; 3],
}

/// The `[c, h, w]` of the stage-`s` features of an `h` x `w` image.
fn feature_dims(s: usize, h: usize, w: usize) -> (usize, usize, usize) {
    ([16, 32, 64][s - 1], h >> s, w >> s)
}

fn case(b: usize, h: usize, w: usize, seed: u64) -> Case {
    let mut rng = Rng::new(seed);
    let image = rng.vec(b * 3 * h * w, -1.0, 1.0);
    let flat = random_params(&mut rng, &tensors());
    let dout = [1, 2, 3].map(|s| {
        let (c, fh, fw) = feature_dims(s, h, w);
        rng.vec(b * c * fh * fw, -1.0, 1.0)
    });
    Case {
        b,
        h,
        w,
        image,
        flat,
        dout,
    }
}

fn len(ts: &[ddlmvs::nn::mlp_train::MlpTensor]) -> usize {
    ts.iter().map(|t| t.len).sum()
}

/// The device side: packed parameters and gradients, and each view call's
/// image and three dL/dF.
struct Device {
    params_buf: Arc<GpuBuffer>,
    grads_buf: Arc<GpuBuffer>,
    params: FeatParams,
    grads: FeatGrads,
    views: Vec<(Fmap, [Fmap; 3])>,
}

/// The parameters of `views[0]`, the images and dL/dF of every view.
fn device(g: &Gpu, views: &[&Case]) -> Device {
    let flat = &views[0].flat;
    let params_buf = g.upload(&[flat.len()], flat).buffer;
    let grads_buf = g.tensor(&[len(&learnable())]).buffer;
    let views = views
        .iter()
        .map(|c| {
            let dout = [1, 2, 3].map(|s| {
                let (ch, fh, fw) = feature_dims(s, c.h, c.w);
                Fmap::upload(g, c.b, ch, fh, fw, &c.dout[s - 1])
            });
            (Fmap::upload(g, c.b, 3, c.h, c.w, &c.image), dout)
        })
        .collect();
    Device {
        params: FeatParams::packed(&params_buf, 0),
        grads: FeatGrads::packed(&grads_buf, 0),
        params_buf,
        grads_buf,
        views,
    }
}

/// What a run gives back: each view's features of stages 1..3, the
/// gradients (packed, summed over the views) and the parameters (packed,
/// running statistics updated once per view).
struct Run {
    out: Vec<[Vec<f32>; 3]>,
    grads: Vec<f32>,
    params: Vec<f32>,
    /// Each view's saved maps: per ConvBnReLU layer (pre-activation, output), and the levels.
    saved: Vec<Saved>,
}

/// A GPU tape's maps, read back.
struct Saved {
    nodes: Vec<(Vec<f32>, Vec<f32>)>,
    levels: Vec<Vec<f32>>,
}

impl Saved {
    fn read(g: &Gpu, t: &FeatTape) -> Saved {
        Saved {
            nodes: t.nodes.iter().map(|n| (n.pre.read(g).unwrap(), n.y.read(g).unwrap())).collect(),
            levels: t.levels.iter().map(|l| l.read(g).unwrap()).collect(),
        }
    }

    /// The twin's tape `cpu` with the GPU's saved maps in place of its own
    /// (the batch statistics recomputed from the GPU's pre-activations), and
    /// the number of elements whose ReLU took the other branch on the GPU.
    fn into_tape(self, host: &MlpHost<f32>, cpu: &FeatHostTape<f32>) -> (FeatHostTape<f32>, usize) {
        let mut t = cpu.clone();
        let mut flips = 0;
        for (i, (pre, y)) in self.nodes.into_iter().enumerate() {
            let (b, oh, ow) = t.out_size(i);
            let dims = (b, y.len() / (b * oh * ow), oh * ow);
            let [_, mean, var, invstd] = bn_relu_t(&pre, &host.layers[i].gamma, &host.layers[i].beta, dims);
            flips += y.iter().zip(&t.nodes[i].y).filter(|(a, c)| (**a > 0.0) != (**c > 0.0)).count();
            if i + 1 < t.nodes.len() {
                t.nodes[i + 1].x = y.clone();
            }
            let n = &mut t.nodes[i];
            (n.pre, n.y, n.mean, n.var, n.invstd) = (pre, y, mean, var, invstd);
        }
        t.levels = self.levels;
        (t, flips)
    }
}

/// Records one forward per view (running statistics updated) and the
/// backwards, the first into the gradients, the others into a scratch copy
/// added to them in view order, as a training step sums its view calls;
/// then runs the list `runs` times, restoring the parameters before each.
fn gpu_runs(g: &Gpu, views: &[&Case], runs: usize) -> Vec<Run> {
    let dev = device(g, views);
    let mut list = CommandList::new();
    let tapes: Vec<FeatTape> = (dev.views.iter())
        .map(|(image, _)| {
            let fwd = FeatForward {
                image,
                params: &dev.params,
                update_running: true,
            };
            record_featurenet_forward(g, &mut list, &fwd).expect("record forward")
        })
        .collect();
    let n = len(&learnable());
    let scratch_buf = g.tensor(&[n]).buffer;
    let scratch = FeatGrads::packed(&scratch_buf, 0);
    for (k, (tape, (_, [d1, d2, d3]))) in tapes.iter().zip(&dev.views).enumerate() {
        let bwd = FeatBackward {
            tape,
            dout: [d1, d2, d3],
            params: &dev.params,
            grads: if k == 0 { &dev.grads } else { &scratch },
        };
        record_featurenet_backward(g, &mut list, &bwd).expect("record backward");
        if k > 0 {
            ReduceRows::add(&scratch_buf, n, &dev.grads_buf, true).record(g, &mut list, "sum");
        }
    }
    let flat = &views[0].flat;
    let params = ddlmvs::gpu::GpuTensor {
        buffer: dev.params_buf.clone(),
        shape: vec![flat.len()],
    };
    (0..runs)
        .map(|k| {
            g.write(&params, flat);
            let t0 = std::time::Instant::now();
            g.run(&list).expect("run");
            println!("run {k}: {:.2} s (the first compiles the pipelines)", t0.elapsed().as_secs_f64());
            Run {
                out: tapes.iter().map(|t| t.out.clone().map(|f| f.read(g).unwrap())).collect(),
                grads: g.read_range(&dev.grads_buf, 0, n).unwrap(),
                params: g.read_range(&dev.params_buf, 0, flat.len()).unwrap(),
                saved: tapes.iter().map(|t| Saved::read(g, t)).collect(),
            }
        })
        .collect()
}

/// The f32 twin's running statistics after one call per tape, in order.
fn running_cpu(flat: &[f32], tapes: &[FeatHostTape<f32>]) -> Vec<f32> {
    let mut stats = running_part(&tensors(), flat);
    for tape in tapes {
        let calls: Vec<(&[f32], &[f32], usize)> = (0..tape.nodes.len())
            .map(|i| {
                let (b, oh, ow) = tape.out_size(i);
                (&tape.nodes[i].mean[..], &tape.nodes[i].var[..], b * oh * ow)
            })
            .collect();
        update_running(&mut stats, &calls);
    }
    stats.concat()
}

/// Max relative difference per learnable tensor (|gpu - cpu| over the twin's
/// largest magnitude), printed; returns the worst.
fn per_tensor(got: &[f32], want: &[f32]) -> f32 {
    let mut at = 0;
    let mut worst = 0f32;
    for t in learnable() {
        let r = max_diff(&got[at..at + t.len], &want[at..at + t.len]).1;
        println!("  d {}: {r:.2e}", t.name);
        worst = worst.max(r);
        at += t.len;
    }
    worst
}

/// The GPU forward and backward of one call per view (the parameters of
/// `views[0]`) against the f32 twin: features, running statistics and every
/// parameter gradient, summed over the views (tolerance 1e-5 each). The
/// twin's backward runs on the GPU forward's saved maps: a pre-activation
/// within rounding of 0 may take the other ReLU branch on the two sides, and
/// one such element moves a gradient by its whole share (1e-3 relative at
/// full size); the forward is compared on the twin's own maps.
fn twin_case(views: &[&Case], what: &str) {
    let g = gpu();
    let t0 = std::time::Instant::now();
    let mut run = gpu_runs(&g, views, 1).remove(0);
    let t_gpu = t0.elapsed().as_secs_f64();
    let flat = &views[0].flat;
    let host = host_params(&learnable_part(&tensors(), flat));
    let tapes: Vec<FeatHostTape<f32>> = (views.iter())
        .map(|c| featurenet_forward_t(&host, &c.image, (c.b, c.h, c.w)))
        .collect();
    let (mut grads, mut flips): (Vec<f32>, usize) = (vec![], 0);
    for ((c, tape), saved) in views.iter().zip(&tapes).zip(std::mem::take(&mut run.saved)) {
        let (mixed, f) = saved.into_tape(&host, tape);
        flips += f;
        let [d1, d2, d3] = &c.dout;
        let gv = featurenet_backward_t(&host, &mixed, [d1, d2, d3]).flat();
        grads = if grads.is_empty() {
            gv
        } else {
            grads.iter().zip(gv).map(|(a, b)| a + b).collect()
        };
    }
    let ro = (run.out.iter().zip(&tapes))
        .flat_map(|(o, t)| (0..3).map(move |s| max_diff(&o[s], &t.out[s]).1))
        .fold(0f32, f32::max);
    let rr = max_diff(&running_part(&tensors(), &run.params).concat(), &running_cpu(flat, &tapes)).1;
    println!("{what}: GPU vs f32 twin, max relative difference per gradient tensor:");
    let rg = per_tensor(&run.grads, &grads);
    let c = views[0];
    println!(
        "{what}, {} view call(s) of B = {}, {}x{}: features {ro:.2e} (tol 1e-5); running statistics {rr:.2e} (tol 1e-5); worst gradient {rg:.2e} (tol 1e-5); ReLU branches that differ from the twin's: {flips}; GPU {t_gpu:.2} s, total {:.2} s",
        views.len(),
        c.b,
        c.w,
        c.h,
        t0.elapsed().as_secs_f64()
    );
    assert!(ro <= 1e-5, "features differ");
    assert!(rr <= 1e-5, "running statistics differ");
    assert!(rg <= 1e-5, "gradients differ");
}

/// (a) Random parameters of the real widths. At 32x64 every level's width is
/// a multiple of 4 (the kernels' vec4 variants only: fewer pipelines to
/// compile); the checkpoint case below runs the unaligned ones.
#[test]
fn featurenet_train_matches_cpu_twin() {
    twin_case(&[&case(2, 32, 64, 7)], "random parameters");
}

/// Two view calls: the running statistics updated twice in call order (each
/// call's own batch statistics), the gradients of the two backwards summed.
#[test]
fn featurenet_two_view_calls_match_cpu_twin() {
    let (a, mut b) = (case(2, 32, 64, 13), case(2, 32, 64, 14));
    b.flat = a.flat.clone();
    twin_case(&[&a, &b], "two view calls");
}

/// (a) The original checkpoint's `feature.*` tensors (the fixture), images in [0, 1].
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn featurenet_train_with_checkpoint_matches_cpu_twin() {
    let Some(path) = common::fixture("weights/patchmatchnet/params_000007.ckpt") else {
        return;
    };
    let dict = ddlmvs::io::safetensors_io::load_weights(&path)
        .expect("load the checkpoint")
        .into_vec();
    let find = |name: &str| dict.iter().find(|(k, _)| k.strip_prefix("module.").unwrap_or(k) == name);
    let mut c = case(2, 32, 48, 11);
    c.image = Rng::new(12).vec(c.image.len(), 0.0, 1.0);
    c.flat = tensors()
        .iter()
        .flat_map(|t| {
            let (_, v) = find(&t.name).unwrap_or_else(|| panic!("{} missing from the checkpoint", t.name));
            assert_eq!(v.data.len(), t.len, "{}", t.name);
            v.data.clone()
        })
        .collect();
    twin_case(&[&c], "params_000007.ckpt");
}

/// (c) Two runs of one recorded list give the same bits: features, gradients,
/// running statistics.
#[test]
fn featurenet_train_same_bits_twice() {
    let g = gpu();
    let c = case(2, 32, 64, 8);
    let runs = gpu_runs(&g, &[&c], 2);
    let (a, b) = (&runs[0], &runs[1]);
    let same_out = (0..3).all(|s| bits(&a.out[0][s]) == bits(&b.out[0][s]));
    let same_grads = bits(&a.grads) == bits(&b.grads);
    let same_params = bits(&a.params) == bits(&b.params);
    let changed = running_part(&tensors(), &a.params) != running_part(&tensors(), &c.flat);
    println!("two runs: same bits features {same_out}, gradients {same_grads}, running statistics {same_params} (updated: {changed})");
    assert!(same_out && same_grads && same_params, "two runs differ");
    assert!(changed, "the running statistics were not updated");
}

// ---- the f64 twin against central differences ---------------------------------------

/// (b) The f64 twin's gradients against central differences of
/// `L = Σ_s Σ w_s · F_s` (fixed random `w_s`) for a few elements of every
/// layer's weight and of some BatchNorm and bias tensors.
#[test]
fn featurenet_twin_matches_central_differences() {
    let t0 = std::time::Instant::now();
    let c = case(2, 16, 24, 9);
    let theta = f64s(&learnable_part(&tensors(), &c.flat));
    let (image, w) = (f64s(&c.image), c.dout.clone().map(|d| f64s(&d)));
    let dims = (c.b, c.h, c.w);
    let loss = |th: &[f64]| {
        let out = featurenet_forward_t(&host_params(th), &image, dims).out;
        (0..3).map(|s| dot(&w[s], &out[s])).sum::<f64>()
    };
    let host = host_params(&theta);
    let tape = featurenet_forward_t(&host, &image, dims);
    let grads = featurenet_backward_t(&host, &tape, [&w[0], &w[1], &w[2]]).flat();
    // one element of each weight; those of a few BatchNorm and bias tensors
    let mut picks = Vec::new();
    let mut at = 0;
    for (k, t) in learnable().iter().enumerate() {
        let some = t.name.ends_with("weight") && !t.name.contains(".bn.") || t.name.ends_with(".bias") && !t.name.contains(".bn.");
        if some || [1, 2, 16, 17, 31, 32].contains(&k) {
            picks.push((t.name.clone(), at + (t.len * 2) / 3));
        }
        at += t.len;
    }
    let sub: Vec<f64> = picks.iter().map(|p| theta[p.1]).collect();
    // eps 1e-5: the loss sums thousands of terms, and its rounding error over
    // 2 eps dominates below (worst 1.1e-6 at 1e-6, 1.3e-7 at 3e-6, 2.3e-8 at 1e-5)
    let fd = central(&sub, 1e-5, &|v| {
        let mut th = theta.clone();
        for (p, &x) in picks.iter().zip(v) {
            th[p.1] = x;
        }
        loss(&th)
    });
    let scale = fd.iter().fold(0f64, |m, v| m.max(v.abs()));
    let mut worst = 0f64;
    for (p, f) in picks.iter().zip(&fd) {
        let e = (grads[p.1] - f).abs() / f.abs().max(1e-3 * scale);
        println!("  d {}[{}]: analytic {:.6e}, central {f:.6e}, rel. {e:.2e}", p.0, p.1, grads[p.1]);
        worst = worst.max(e);
    }
    println!(
        "f64 twin vs central differences (eps 1e-5), B = {}, {}x{}, {} elements: worst {worst:.2e} (tol 1e-6); {:.2} s",
        c.b,
        c.w,
        c.h,
        picks.len(),
        t0.elapsed().as_secs_f64()
    );
    assert!(worst <= 1e-6, "f64 twin vs central differences");
}

// ---- refusals -----------------------------------------------------------------------------

/// (d) Bad inputs are errors naming the tensor, not panics.
#[test]
fn featurenet_train_refuses_bad_input() {
    let g = gpu();
    let c = case(2, 16, 16, 10);
    let dev = device(&g, &[&c]);
    let (image, dout) = &dev.views[0];
    let mut list = CommandList::new();
    let not8 = Fmap::new(&g, 2, 3, 20, 16);
    let four = Fmap::new(&g, 2, 4, 16, 16);
    let single = Fmap::new(&g, 1, 3, 8, 8);
    let huge = Fmap {
        h: 2048,
        w: 2048,
        ..Fmap::new(&g, 2, 3, 8, 8)
    };
    let short = FeatParams::new(|_, len| Some(ParamSlice::new(dev.params_buf.clone(), 0, len - 1))).unwrap();
    let cases: [(&str, &Fmap, &FeatParams, &str); 5] = [
        ("two 2048x2048 images (t1 over one binding)", &huge, &dev.params, "MiB"),
        ("20x16 image", &not8, &dev.params, "image"),
        ("4 channels", &four, &dev.params, "image"),
        ("one value per channel at 1/8 size", &single, &dev.params, "image"),
        ("short parameter slices", image, &short, "feature.conv0.conv.weight"),
    ];
    for (what, image, params, names) in cases {
        let fwd = FeatForward {
            image,
            params,
            update_running: true,
        };
        let e = record_featurenet_forward(&g, &mut list, &fwd)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        println!("forward refuses {what}: {e}");
        assert!(e.to_string().contains(names), "{what}: the error does not name `{names}`");
    }
    let gone = "feature.conv3.bn.running_var";
    let some = |name: &str, len| (name != gone).then(|| ParamSlice::new(dev.params_buf.clone(), 0, len));
    let e = FeatParams::new(some).err().expect("a missing tensor accepted");
    println!("parameters refuse a missing tensor: {e}");
    assert!(e.to_string().contains(gone));
    let e = FeatGrads::new(|name, len| (name != "feature.inner1.bias").then(|| ParamSlice::new(dev.grads_buf.clone(), 0, len)))
        .err()
        .expect("a missing gradient accepted");
    println!("gradients refuse a missing tensor: {e}");
    let fwd = FeatForward {
        image,
        params: &dev.params,
        update_running: true,
    };
    let tape = record_featurenet_forward(&g, &mut list, &fwd).expect("a good forward");
    let wrong = Fmap::new(&g, 2, 32, 4, 8);
    let bwd = FeatBackward {
        tape: &tape,
        dout: [&dout[0], &wrong, &dout[2]],
        params: &dev.params,
        grads: &dev.grads,
    };
    let e = record_featurenet_backward(&g, &mut list, &bwd).expect_err("a wrong dout accepted");
    println!("backward refuses dout of another shape: {e}");
    assert!(e.to_string().contains("stage 2"));
}

// ---- against the inference FeatureNet ---------------------------------------------------

/// (e) With every running statistic set to its layer's batch statistics of a
/// one-image call, eval-mode BatchNorm is the train-mode one: the twin's
/// forward must then be the inference FeatureNet's (src/model/featurenet.rs,
/// held to PyTorch by the parity tests), which checks the wiring, layer
/// order, strides and pyramid of the training graph against the validated
/// path.
#[test]
fn featurenet_train_forward_is_the_inference_net_at_its_batch_statistics() {
    let g = gpu();
    let c = case(1, 32, 64, 15);
    let host = host_params(&learnable_part(&tensors(), &c.flat));
    let tape = featurenet_forward_t(&host, &c.image, (1, c.h, c.w));
    let mut pairs = Vec::new();
    let (mut at, mut node) = (0, 0);
    for l in layers() {
        for (k, t) in l.tensors().into_iter().enumerate() {
            let shape = if k == 0 { l.geom.weight_shape().to_vec() } else { vec![t.len] };
            let mut v = c.flat[at..at + t.len].to_vec();
            at += t.len;
            if t.name.ends_with("running_mean") {
                v = tape.nodes[node].mean.clone();
            } else if t.name.ends_with("running_var") {
                v = tape.nodes[node].var.clone();
                node += 1;
            }
            pairs.push((t.name, ddlmvs::HostTensor::new(shape, v)));
        }
    }
    let net = ddlmvs::model::featurenet::FeatureNet::load(&ddlmvs::model::weights::Weights::from_pairs(pairs), &g).expect("load");
    let image = g.upload(&[3, c.h, c.w], &c.image);
    let mut list = CommandList::new();
    let maps = net.record(&g, &mut list, &image);
    g.run(&list).expect("run");
    let mut worst = 0f32;
    for s in 1..=3 {
        let hwc = g.read(maps.stage(s)).unwrap();
        let (ch, fh, fw) = feature_dims(s, c.h, c.w);
        let chw: Vec<f32> = (0..ch * fh * fw).map(|i| hwc[(i % (fh * fw)) * ch + i / (fh * fw)]).collect();
        let r = max_diff(&chw, &tape.out[s - 1]).1;
        println!("stage {s}: inference FeatureNet vs train-mode twin at its batch statistics, max relative difference {r:.2e} (tol 1e-5)");
        worst = worst.max(r);
    }
    assert!(worst <= 1e-5, "the train-mode forward is not the inference FeatureNet");
}
