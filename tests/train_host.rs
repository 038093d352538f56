//! Host-side pieces of the training loop: the seeded generator, PyTorch's default
//! initialisation, training checkpoints, the loss chart and metrics lines, and the
//! crop/batch sampling with its depth-unit mapping. No GPU is used.

mod common;
use common::fixture;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ddlmvs::HostTensor;
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::io::safetensors_io::{load_safetensors, load_safetensors_with_metadata, save_safetensors};
use ddlmvs::train::data::{Batch, TrainView, UnitScale, crop_at, depth_scale_for, sample_batch, sample_crop, stack_batch};
use ddlmvs::train::init::{TensorRole, conv_fan_in, head_tensors, init_head, init_tensor, role_of};
use ddlmvs::train::plot::{JsonValue, append_jsonl, json_object, render_loss_curve, series_colour, write_loss_curve_png};
use ddlmvs::train::rng::Rng;
use ddlmvs::train::state::{
    TrainState, checkpoint_path, latest_checkpoint, list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint,
};

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs_train_host_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

// ---------------------------------------------------------------------------------------
// Rng

#[test]
fn rng_matches_published_sequences_and_restores_its_state() {
    // xoshiro256** from the state {1, 2, 3, 4}: the reference implementation's first outputs.
    let mut r = Rng::from_state([1, 2, 3, 4]).unwrap();
    let first: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
    println!("xoshiro256** from [1,2,3,4]: {first:?}");
    assert_eq!(first, [11520, 0, 1509978240, 1215971899390074240]);
    // Seeding through splitmix64: seed 0's first splitmix output is 0xe220a8397b1dcdaf.
    assert_eq!(Rng::new(0).state()[0], 0xe220a8397b1dcdaf);
    // Seed 42, computed with an independent (Python) implementation of both generators.
    let mut r = Rng::new(42);
    assert_eq!(
        r.state(),
        [0xbdd732262feb6e95, 0x28efe333b266f103, 0x47526757130f9f52, 0x581ce1ff0e4ae394]
    );
    assert_eq!(
        [r.next_u64(), r.next_u64(), r.next_u64()],
        [0x15780b2e0c2ec716, 0x6104d9866d113a7e, 0xae17533239e499a1]
    );

    // Same seed, same sequence; other seed, other sequence.
    let seq = |seed| {
        let mut r = Rng::new(seed);
        (0..1000).map(|_| r.next_u64()).collect::<Vec<_>>()
    };
    assert_eq!(seq(7), seq(7));
    assert_ne!(seq(7), seq(8));

    // Save mid-stream, restore, and continue identically (through every draw kind).
    let mut a = Rng::new(99);
    for _ in 0..37 {
        a.next_u64();
    }
    let mut b = Rng::from_state(a.state()).unwrap();
    for i in 0..500 {
        assert_eq!(a.uniform_f32().to_bits(), b.uniform_f32().to_bits(), "draw {i}");
        assert_eq!(a.below(1 + i), b.below(1 + i));
        assert_eq!(a.range_f32(-2.0, 3.0).to_bits(), b.range_f32(-2.0, 3.0).to_bits());
    }
    assert_eq!(a, b);
    let e = Rng::from_state([0; 4]).unwrap_err().to_string();
    println!("all-zero state: {e}");
    assert!(e.contains("all zero"), "{e}");
}

#[test]
fn rng_draws_are_in_range_and_uniform() {
    let mut r = Rng::new(1);
    let n = 200_000;
    let u: Vec<f32> = (0..n).map(|_| r.uniform_f32()).collect();
    assert!(u.iter().all(|v| (0.0..1.0).contains(v)));
    let mean = u.iter().map(|v| *v as f64).sum::<f64>() / n as f64;
    // The mean of n uniforms has sd 1/sqrt(12 n) = 6.5e-4; allow 5 sd.
    println!("uniform_f32 mean over {n}: {mean:.5} (tolerance 0.5 +- 3.2e-3)");
    assert!((mean - 0.5).abs() < 3.2e-3);
    let g: Vec<f32> = (0..n).map(|_| r.range_f32(-3.0, -1.0)).collect();
    assert!(g.iter().all(|v| (-3.0..-1.0).contains(v)));
    // A degenerate interval gives its one point.
    assert_eq!(r.range_f32(2.5, 2.5), 2.5);

    // below(10): chi-square over the 10 bins (9 degrees of freedom; 99.9 % quantile 27.9).
    let mut bins = [0usize; 10];
    for _ in 0..n {
        bins[r.below(10)] += 1;
    }
    let expect = n as f64 / 10.0;
    let chi2: f64 = bins.iter().map(|&c| (c as f64 - expect).powi(2) / expect).sum();
    println!("below(10) bins {bins:?}, chi-square {chi2:.2} (tolerance < 27.9)");
    assert!(chi2 < 27.9);
    assert!((0..1000).all(|_| r.below(1) == 0));
    let big = usize::MAX / 3 * 2;
    assert!((0..1000).all(|_| r.below(big) < big));

    let mut v: Vec<usize> = (0..50).collect();
    r.shuffle(&mut v);
    let mut sorted = v.clone();
    sorted.sort();
    assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    assert_ne!(v, sorted, "a shuffle of 50 items left them in order");
}

// ---------------------------------------------------------------------------------------
// Init

/// Mean, variance and largest |v| of `v`.
fn stats(v: &[f32]) -> (f64, f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().map(|x| *x as f64).sum::<f64>() / n;
    let var = v.iter().map(|x| (*x as f64 - mean).powi(2)).sum::<f64>() / n;
    let max = v.iter().map(|x| x.abs() as f64).fold(0.0, f64::max);
    (mean, var, max)
}

/// Check U(-b, b) statistics: mean 0 within 5 sd, variance b^2/3 within 2 %,
/// |v| < b and the largest |v| within `reach` of b.
fn check_uniform(name: &str, v: &[f32], b: f64, reach: f64) {
    let (mean, var, max) = stats(v);
    let sd_mean = b / 3f64.sqrt() / (v.len() as f64).sqrt();
    println!(
        "{name}: n {}, bound {b:.6}, mean {mean:.3e} (tolerance {:.2e}), var/(b^2/3) {:.4} (tolerance 1 +- 0.02), max|v|/b {:.6} (tolerance [{:.4}, 1))",
        v.len(),
        5.0 * sd_mean,
        var / (b * b / 3.0),
        max / b,
        1.0 - reach
    );
    assert!(mean.abs() < 5.0 * sd_mean, "{name}: mean {mean}");
    assert!((var / (b * b / 3.0) - 1.0).abs() < 0.02, "{name}: variance {var}");
    assert!(max < b, "{name}: |v| {max} reaches the bound {b}");
    assert!(max > b * (1.0 - reach), "{name}: |v| {max} stays far from the bound {b}");
}

#[test]
fn init_follows_pytorch_default_distributions() {
    let mut rng = Rng::new(23);
    // Conv2d [128, 64, 5, 5]: fan_in 1600, b = 1/40.
    let shape = [128, 64, 5, 5];
    let w = init_tensor("upsample_net.mlpconv5.conv.weight", &shape, &mut rng);
    assert_eq!(w.len(), 204_800);
    check_uniform("mlpconv5.conv.weight", &w, 1.0 / 40.0, 1e-3);
    // ConvTranspose2d [128, 64, 3, 3]: torch's fan_in is dim 1 * k * k = 576 (not 128*9).
    let t = init_tensor("upsample_net.mlpdeconv6.weight", &[128, 64, 3, 3], &mut rng);
    check_uniform("mlpdeconv6.weight (transposed)", &t, 1.0 / 24.0, 1e-3);
    assert_eq!(conv_fan_in(&[128, 64, 3, 3]), 576);
    // Conv bias: the bound of its weight's fan_in (mlpconvOut: 32 inputs, 1x1).
    let mut bias = Vec::new();
    for _ in 0..20_000 {
        bias.extend(init_tensor("upsample_net.mlpconvOut.bias", &[6], &mut rng));
    }
    check_uniform("mlpconvOut.bias (many draws)", &bias, 1.0 / 32f64.sqrt(), 1e-3);
    // BatchNorm.
    for (leaf, want) in [("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)] {
        for bn in ["upsample_net.bn", "upsample_net.bn64", "upsample_net.mlpconv2.bn"] {
            let v = init_tensor(&format!("{bn}.{leaf}"), &[32], &mut rng);
            assert!(v.iter().all(|x| *x == want), "{bn}.{leaf}");
        }
    }
    assert_eq!(role_of("upsample_net.bn16.weight"), Some(TensorRole::BnWeight));
    assert_eq!(role_of("upsample_net.deconv.weight"), Some(TensorRole::Weight));
    assert_eq!(role_of("upsample_net.bnx.weight"), Some(TensorRole::Weight));
    assert_eq!(role_of("upsample_net.conv0.bn.num_batches_tracked"), None);

    // Same seed, same values; the whole head initialises within each tensor's bound.
    let a = init_head(&mut Rng::new(5));
    assert_eq!(a, init_head(&mut Rng::new(5)));
    assert_ne!(a, init_head(&mut Rng::new(6)));
    for (name, t) in a.iter() {
        if role_of(name) == Some(TensorRole::Weight) {
            let b = 1.0 / (conv_fan_in(&t.shape) as f32).sqrt();
            assert!(t.data.iter().all(|v| v.abs() < b), "{name}");
        }
    }
}

#[test]
#[should_panic(expected = "cannot tell what `upsample_net.conv0.bn.num_batches_tracked` is")]
fn init_refuses_an_unknown_name() {
    init_tensor("upsample_net.conv0.bn.num_batches_tracked", &[], &mut Rng::new(1));
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn head_tensor_list_matches_the_reference_state_dict() {
    let list = head_tensors();
    let count = |pred: &dyn Fn(&str, TensorRole) -> bool| -> usize {
        list.iter()
            .filter(|(n, _, r)| pred(n, *r))
            .map(|(_, s, _)| s.iter().product::<usize>())
            .sum()
    };
    let is_front = |n: &str| {
        ["conv0.", "conv1.", "conv2.", "deconv.", "bn."]
            .iter()
            .any(|p| n.starts_with(&format!("upsample_net.{p}")))
    };
    let front = count(&|n, r| r.is_learnable() && is_front(n));
    let unet = count(&|n, r| r.is_learnable() && !is_front(n));
    let stats = count(&|_, r| !r.is_learnable());
    println!(
        "learnable: front {front} (SPEC 1,504), U-Net {unet} (SPEC 585,798); running-stat floats {stats}; {} tensors",
        list.len()
    );
    assert_eq!(front, 1504);
    assert_eq!(unet, 585_798);
    assert_eq!(stats, 2 * (4 * 8 + 16 + 32 + 32 + 64 + 64 + 128 + 128 + 64 + 32 + 16));
    let mut names: Vec<&str> = list.iter().map(|(n, _, _)| n.as_str()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), list.len(), "duplicate names");
    for (n, s, r) in &list {
        assert!(n.starts_with("upsample_net."), "{n}");
        assert_eq!(role_of(n), Some(*r), "{n}");
        assert_eq!(init_tensor(n, s, &mut Rng::new(0)).len(), s.iter().product::<usize>());
    }

    let Some(p) = fixture("reference/ddl/ddl_head_seed23.weights.safetensors") else {
        return;
    };
    let sd = load_safetensors(&p).unwrap();
    for (n, s, _) in &list {
        let t = sd.get(n).unwrap_or_else(|| panic!("{n} is not in the reference state dict"));
        assert_eq!(&t.shape, s, "{n}");
    }
    let extra: Vec<&str> = sd.names().filter(|n| !list.iter().any(|(m, _, _)| m == n)).collect();
    println!("reference tensors not listed (float only; num_batches_tracked is int64 and dropped on load): {extra:?}");
    assert!(
        extra
            .iter()
            .all(|n| n.starts_with("upsample_net.conv3.") || n.starts_with("upsample_net.res.") || n.ends_with("num_batches_tracked")),
        "{extra:?}"
    );
    assert_eq!(extra.len(), 6, "conv3.conv.weight, conv3.bn.* (4) and res.weight");
}

// ---------------------------------------------------------------------------------------
// Checkpoints

/// A state with random moments, a used generator and an awkward config string.
fn sample_state() -> TrainState {
    let mut s = TrainState::fresh(11, "{\"lr\":0.001,\"note\":\"quote \\\" and\nnewline\"}");
    let mut r = Rng::new(3);
    for sd in [&mut s.adam_m, &mut s.adam_v] {
        let names: Vec<String> = sd.names().map(String::from).collect();
        for n in names {
            let t = sd.get(&n).unwrap().clone();
            let data = (0..t.len()).map(|_| r.range_f32(0.0, 1e-3)).collect();
            sd.insert(n, HostTensor::new(t.shape, data));
        }
    }
    // Values whose bits must survive: a subnormal, negative zero, a huge value.
    let w = s.params.get("upsample_net.conv0.conv.weight").unwrap().clone();
    let mut d = w.data.clone();
    d[0] = f32::from_bits(1);
    d[1] = -0.0;
    d[2] = 3.0e38;
    s.params.insert("upsample_net.conv0.conv.weight", HostTensor::new(w.shape, d));
    for _ in 0..5 {
        s.rng.next_u64();
    }
    s.step = 12_345;
    s
}

/// Every value of two state dicts equal bit for bit, in the same order.
fn same_bits(a: &StateDict, b: &StateDict) -> bool {
    a.len() == b.len()
        && a.iter().zip(b.iter()).all(|((na, ta), (nb, tb))| {
            na == nb && ta.shape == tb.shape && ta.data.iter().zip(&tb.data).all(|(x, y)| x.to_bits() == y.to_bits())
        })
}

#[test]
fn checkpoint_round_trip_is_bit_exact() {
    let dir = tmp_dir("ckpt_rt");
    let s = sample_state();
    let p = checkpoint_path(&dir, s.step);
    save_checkpoint(&p, &s).unwrap();
    assert!(p.ends_with("ckpt_00012345.safetensors"));
    let back = load_checkpoint(&p).unwrap();
    let bytes = std::fs::metadata(&p).unwrap().len();
    println!(
        "checkpoint {} bytes: {} params, {} + {} moments, step {}, config {:?}",
        bytes,
        back.params.len(),
        back.adam_m.len(),
        back.adam_v.len(),
        back.step,
        back.config
    );
    assert!(same_bits(&back.params, &s.params));
    assert!(same_bits(&back.adam_m, &s.adam_m));
    assert!(same_bits(&back.adam_v, &s.adam_v));
    assert_eq!(
        (back.step, back.rng.state(), back.config.as_str()),
        (s.step, s.rng.state(), s.config.as_str())
    );
    // The restored generator continues the sequence.
    let (mut a, mut b) = (s.rng.clone(), back.rng.clone());
    assert_eq!(a.next_u64(), b.next_u64());
    assert!(!ddlmvs::io::atomic::temp_path_for(&p).exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Let `write` make `dir/name`, expect `load_checkpoint` to refuse it naming the file,
/// and return the message.
fn refusal(dir: &Path, name: &str, write: impl FnOnce(&Path)) -> String {
    let p = dir.join(name);
    write(&p);
    let e = load_checkpoint(&p).expect_err("a bad checkpoint was accepted").to_string();
    println!("{name}: {e}");
    assert!(e.contains(name), "the error does not name the file: {e}");
    e
}

#[test]
fn checkpoint_refuses_bad_files_naming_file_and_tensor() {
    let dir = tmp_dir("ckpt_bad");
    let good = sample_state();

    let e = refusal(&dir, "truncated.safetensors", |p| {
        save_checkpoint(p, &good).unwrap();
        let bytes = std::fs::read(p).unwrap();
        std::fs::write(p, &bytes[..bytes.len() - 100]).unwrap();
    });
    assert!(e.contains("not a valid safetensors file"), "{e}");

    let e = refusal(&dir, "missing.safetensors", |p| {
        let mut s = good.clone();
        s.params.remove("upsample_net.mlpconv3.bn.running_var");
        save_checkpoint(p, &s).unwrap();
    });
    assert!(e.contains("`upsample_net.mlpconv3.bn.running_var`") && e.contains("missing"), "{e}");

    let e = refusal(&dir, "missing_moment.safetensors", |p| {
        let s = good.clone();
        let (mut sd, meta) = encode_raw(&s);
        sd.remove("adam.v.upsample_net.mlpconvOut.bias");
        save_safetensors(p, &sd, Some(&meta)).unwrap();
    });
    assert!(e.contains("`adam.v.upsample_net.mlpconvOut.bias`") && e.contains("missing"), "{e}");

    let e = refusal(&dir, "shape.safetensors", |p| {
        let mut s = good.clone();
        let name = "upsample_net.mlpconv1.conv.weight";
        let t = HostTensor::zeros(vec![32, 16, 3, 3]);
        s.params.insert(name, t.clone());
        s.adam_m.insert(name, t.clone());
        s.adam_v.insert(name, t);
        save_checkpoint(p, &s).unwrap();
    });
    assert!(
        e.contains("`upsample_net.mlpconv1.conv.weight`") && e.contains("[32, 16, 3, 3]") && e.contains("[32, 16, 5, 5]"),
        "{e}"
    );

    let e = refusal(&dir, "nan.safetensors", |p| {
        let mut s = good.clone();
        let name = "upsample_net.mlpconv4.conv.weight";
        let mut t = s.adam_v.get(name).unwrap().clone();
        t.data[17] = f32::NAN;
        s.adam_v.insert(name, t);
        save_checkpoint(p, &s).unwrap();
    });
    assert!(
        e.contains("`adam.v.upsample_net.mlpconv4.conv.weight`") && e.contains("NaN") && e.contains("index 17"),
        "{e}"
    );

    let e = refusal(&dir, "negative_v.safetensors", |p| {
        let mut s = good.clone();
        let name = "upsample_net.bn.weight";
        let mut t = s.adam_v.get(name).unwrap().clone();
        t.data[3] = -1e-9;
        s.adam_v.insert(name, t);
        save_checkpoint(p, &s).unwrap();
    });
    assert!(e.contains("`adam.v.upsample_net.bn.weight`") && e.contains("negative"), "{e}");

    let e = refusal(&dir, "extra.safetensors", |p| {
        let mut s = good.clone();
        s.params.insert("upsample_net.res.weight", HostTensor::zeros(vec![1, 8, 3, 3]));
        save_checkpoint(p, &s).unwrap();
    });
    assert!(e.contains("`upsample_net.res.weight`") && e.contains("not expected"), "{e}");

    for (file, key, value, needle) in [
        ("bad_step.safetensors", "step", "12x", "step `12x`"),
        ("bad_rng.safetensors", "rng", "1,2,3", "rng state"),
        ("zero_rng.safetensors", "rng", "0,0,0,0", "all zero"),
        ("bad_format.safetensors", "format", "something-else", "format `something-else`"),
    ] {
        let e = refusal(&dir, file, |p| {
            let (sd, mut meta) = encode_raw(&good);
            meta.insert(key.to_string(), value.to_string());
            save_safetensors(p, &sd, Some(&meta)).unwrap();
        });
        assert!(e.contains(needle), "{e}");
    }

    // Saving refuses moments that do not match the parameters.
    let mut s = good.clone();
    s.adam_m.insert("upsample_net.bn.bias", HostTensor::zeros(vec![9]));
    let e = save_checkpoint(&dir.join("never.safetensors"), &s).unwrap_err().to_string();
    println!("save refusal: {e}");
    assert!(e.contains("upsample_net.bn.bias") && e.contains("[9]"), "{e}");
    assert!(!dir.join("never.safetensors").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The tensors and metadata of a saved checkpoint, to tamper with.
fn encode_raw(s: &TrainState) -> (StateDict, BTreeMap<String, String>) {
    let dir = tmp_dir("ckpt_raw");
    let p = dir.join("raw.safetensors");
    save_checkpoint(&p, s).unwrap();
    let out = load_safetensors_with_metadata(&p).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    out
}

#[test]
fn checkpoint_listing_latest_and_pruning() {
    let dir = tmp_dir("ckpt_list");
    assert!(list_checkpoints(&dir.join("absent")).unwrap().is_empty());
    assert_eq!(latest_checkpoint(&dir).unwrap(), None);
    for step in [10u64, 2, 100, 123_456_789] {
        std::fs::write(checkpoint_path(&dir, step), b"x").unwrap();
    }
    for other in [
        "ckpt_00000005.safetensors.tmp",
        "ckpt_5.safetensors",
        "notes.txt",
        "ckpt_0000000a.safetensors",
    ] {
        std::fs::write(dir.join(other), b"x").unwrap();
    }
    let steps: Vec<u64> = list_checkpoints(&dir).unwrap().into_iter().map(|(s, _)| s).collect();
    println!("listed steps {steps:?}");
    assert_eq!(steps, [2, 10, 100, 123_456_789]);
    assert_eq!(latest_checkpoint(&dir).unwrap(), Some(checkpoint_path(&dir, 123_456_789)));
    let removed = prune_checkpoints(&dir, 2).unwrap();
    assert_eq!(removed, [checkpoint_path(&dir, 2), checkpoint_path(&dir, 10)]);
    let steps: Vec<u64> = list_checkpoints(&dir).unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, [100, 123_456_789]);
    assert!(dir.join("notes.txt").exists());
    assert!(prune_checkpoints(&dir, 5).unwrap().is_empty());
    let e = prune_checkpoints(&dir, 0).unwrap_err().to_string();
    assert!(e.contains("at least 1"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------
// Plot and metrics

/// Synthetic loss curves: a decaying total and four terms, one with a NaN gap.
fn loss_series() -> Vec<(&'static str, Vec<(u64, f32)>)> {
    let names = ["total", "depth", "edge", "smooth", "bimodal"];
    let scale = [110.0f32, 51.0, 1.2, 0.11, 5.7];
    names
        .iter()
        .zip(scale)
        .map(|(n, s)| {
            let pts = (0..400u64)
                .map(|k| {
                    let step = k * 25;
                    let v = s * (0.05 + (-(step as f32) / 3000.0).exp()) * (1.0 + 0.1 * ((k as f32) * 0.7).sin());
                    (step, if *n == "edge" && (100..110).contains(&k) { f32::NAN } else { v })
                })
                .collect();
            (*n, pts)
        })
        .collect()
}

#[test]
fn loss_curve_png_is_written_and_drawn() {
    let dir = tmp_dir("plot");
    let owned = loss_series();
    let series: Vec<(&str, &[(u64, f32)])> = owned.iter().map(|(n, p)| (*n, p.as_slice())).collect();
    let p = dir.join("loss.png");
    let t0 = std::time::Instant::now();
    write_loss_curve_png(&p, &series, "DDL head training loss").unwrap();
    println!("wrote {} in {:?}", p.display(), t0.elapsed());
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (900, 500));
    let px: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    let non_white = px.iter().filter(|c| **c != [255, 255, 255]).count();
    let dark = px.iter().filter(|c| c.iter().all(|v| *v < 80)).count();
    println!("non-white pixels {non_white} of {}, dark (text, axes) {dark}", px.len());
    assert!(non_white > 20_000 && non_white < px.len() / 2, "{non_white}");
    assert!(dark > 3_000, "too little text and frame: {dark}");
    for (i, (name, _)) in series.iter().enumerate() {
        let c = series_colour(i);
        let n = px.iter().filter(|p| **p == c).count();
        println!("series {name} ({c:?}): {n} pixels (tolerance > 1000)");
        assert!(n > 1_000, "series {name} barely drawn: {n} pixels");
    }
    // Colours are distinct; a larger value lies higher (log axis, smaller row index).
    for i in 0..series.len() {
        for j in 0..i {
            assert_ne!(series_colour(i), series_colour(j));
        }
    }
    let mean_row = |c: [u8; 3]| {
        let rows: Vec<usize> = px.iter().enumerate().filter(|(_, p)| **p == c).map(|(k, _)| k / 900).collect();
        rows.iter().sum::<usize>() as f64 / rows.len() as f64
    };
    let (r_total, r_smooth) = (mean_row(series_colour(0)), mean_row(series_colour(3)));
    println!("mean row of total {r_total:.1}, of smooth {r_smooth:.1}");
    assert!(r_total + 100.0 < r_smooth);

    // Degenerate inputs still make a valid chart; too small a size is refused.
    let flat = [(0u64, 1.0f32)];
    let empty: [(u64, f32); 0] = [];
    for s in [
        vec![],
        vec![("one", &flat[..])],
        vec![("none", &empty[..]), ("neg", &[(3u64, -1.0f32)][..])],
    ] {
        let rgb = render_loss_curve(&s, "edge cases", 400, 240).unwrap();
        assert_eq!(rgb.len(), 400 * 240 * 3);
    }
    let e = render_loss_curve(&series, "t", 100, 100).unwrap_err().to_string();
    assert!(e.contains("100x100"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn metrics_lines_are_valid_json() {
    let dir = tmp_dir("jsonl");
    let p = dir.join("metrics.jsonl");
    append_jsonl(
        &p,
        &[
            ("step", 3u64.into()),
            ("loss", 0.125f32.into()),
            ("bad", f32::NAN.into()),
            ("name", "a\"b\\c\n".into()),
        ],
    )
    .unwrap();
    append_jsonl(
        &p,
        &[
            ("x", 0.1f32.into()),
            ("tiny", 1e-30f64.into()),
            ("huge", 3e20f32.into()),
            ("inf", f64::INFINITY.into()),
            ("neg", (-7i64).into()),
            ("ok", true.into()),
            ("none", JsonValue::Null),
        ],
    )
    .unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    println!("{text}");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], r#"{"step":3,"loss":0.125,"bad":null,"name":"a\"b\\c\n"}"#);
    assert_eq!(
        lines[1],
        r#"{"x":0.1,"tiny":1e-30,"huge":3e20,"inf":null,"neg":-7,"ok":true,"none":null}"#
    );
    // Enough digits: every f32 and f64 reads back exactly.
    let mut r = Rng::new(4);
    for _ in 0..2000 {
        let v = f32::from_bits((r.next_u64() >> 32) as u32);
        if !v.is_finite() {
            continue;
        }
        let s = json_object(&[("v", v.into())]);
        let num = &s[5..s.len() - 1];
        assert_eq!(num.parse::<f32>().unwrap().to_bits(), v.to_bits(), "{s}");
        let d = f64::from_bits(r.next_u64());
        if d.is_finite() {
            let s = json_object(&[("v", d.into())]);
            assert_eq!(s[5..s.len() - 1].parse::<f64>().unwrap().to_bits(), d.to_bits(), "{s}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------
// Crops, batches, units

/// A view whose values encode their position: image `c*10000 + y*100 + x` (scaled into
/// [0, 1] by 1e-6), depth_gt `y*100 + x`, mask `x % 3 == 0`, stage-1 `1000 + j*100 + i`.
fn coded_view(h: usize, w: usize) -> TrainView {
    let image = (0..3 * h * w)
        .map(|k| {
            let (c, y, x) = (k / (h * w), k / w % h, k % w);
            (c * 10000 + y * 100 + x) as f32 * 1e-6
        })
        .collect();
    let gt = (0..h * w).map(|k| ((k / w) * 100 + k % w) as f32).collect();
    let mask = (0..h * w).map(|k| (k % w).is_multiple_of(3) as u8 as f32).collect();
    let half = (0..h * w / 4).map(|k| (1000 + (k / (w / 2)) * 100 + k % (w / 2)) as f32).collect();
    TrainView::new(
        HostTensor::new(vec![3, h, w], image),
        HostTensor::new(vec![h / 2, w / 2], half),
        HostTensor::new(vec![h, w], gt),
        HostTensor::new(vec![h, w], mask),
        -1.0,
        9000.0,
    )
    .unwrap()
}

#[test]
fn crops_are_even_inside_and_aligned() {
    let view = coded_view(40, 58);
    let mut rng = Rng::new(17);
    let mut seen_y = std::collections::BTreeSet::new();
    let mut seen_x = std::collections::BTreeSet::new();
    for k in 0..400 {
        let (ch, cw) = ([8, 16, 24, 40][k % 4], [8, 24, 32, 56][k / 4 % 4]);
        let c = sample_crop(&view, ch, cw, k % 3 == 0, &mut rng).unwrap();
        assert!(c.y0.is_multiple_of(2) && c.x0.is_multiple_of(2), "odd corner {} {}", c.y0, c.x0);
        assert!(c.y0 + ch <= 40 && c.x0 + cw <= 58);
        assert_eq!(c.view.image.shape, [3, ch, cw]);
        assert_eq!(c.view.depth_stage1.shape, [ch / 2, cw / 2]);
        // Every pixel's value names its source pixel; the half-size depth lies under it.
        for y in 0..ch {
            for x in 0..cw {
                let sx = if c.flipped { c.x0 + cw - 1 - x } else { c.x0 + x };
                let sy = c.y0 + y;
                assert_eq!(c.view.depth_gt.data[y * cw + x], (sy * 100 + sx) as f32);
                assert_eq!(
                    c.view.depth_stage1.data[(y / 2) * (cw / 2) + x / 2],
                    (1000 + (sy / 2) * 100 + sx / 2) as f32
                );
            }
        }
    }
    // Every even position is reachable (2000 draws over 17 x 26 positions).
    for _ in 0..2000 {
        let c = sample_crop(&view, 8, 8, false, &mut rng).unwrap();
        seen_y.insert(c.y0);
        seen_x.insert(c.x0);
    }
    println!(
        "8x8 crops: {} distinct y0 (of 17 even positions), {} distinct x0 (of 26)",
        seen_y.len(),
        seen_x.len()
    );
    assert_eq!(seen_y.len(), 17);
    assert_eq!(seen_x.len(), 26);
    // The full-size crop has a single position.
    let c = sample_crop(&view, 40, 56, false, &mut rng).unwrap();
    assert_eq!(c.y0, 0);
}

#[test]
fn crop_refusals_name_the_sizes() {
    let view = coded_view(40, 58);
    let mut rng = Rng::new(1);
    let cases: [(usize, usize, &[&str]); 4] = [
        (12, 16, &["12x16", "multiples of 8"]),
        (16, 0, &["16x0", "multiples of 8"]),
        (48, 16, &["48x16", "40x58", "larger"]),
        (16, 64, &["16x64", "40x58", "larger"]),
    ];
    for (h, w, needles) in cases {
        let e = sample_crop(&view, h, w, false, &mut rng).unwrap_err().to_string();
        println!("crop {h}x{w}: {e}");
        for n in needles {
            assert!(e.contains(n), "{e}");
        }
    }
    let e = crop_at(&view, 3, 0, 8, 8, false).unwrap_err().to_string();
    println!("odd corner: {e}");
    assert!(e.contains("y0 3") && e.contains("even"), "{e}");
    let e = crop_at(&view, 0, 52, 8, 8, false).unwrap_err().to_string();
    assert!(e.contains("x0 52") && e.contains("40x58"), "{e}");
    let mut bad = view.clone();
    bad.depth_stage1 = HostTensor::zeros(vec![20, 28]);
    let e = bad.validate().unwrap_err().to_string();
    println!("bad view: {e}");
    assert!(
        e.contains("depth_stage1") && e.contains("[20, 28]") && e.contains("[20, 29]"),
        "{e}"
    );
}

#[test]
fn flip_mirrors_a_hand_made_view() {
    // 8x16 view, crop 8x8 at x0 = 4: columns 4..12 mirrored.
    let view = coded_view(8, 16);
    let c = crop_at(&view, 0, 4, 8, 8, true).unwrap();
    assert!(c.flipped);
    // depth_gt row 0 holds x; row 7 holds 700 + x; mirrored: 11, 10, ..., 4.
    assert_eq!(&c.view.depth_gt.data[0..8], &[11.0, 10.0, 9.0, 8.0, 7.0, 6.0, 5.0, 4.0]);
    assert_eq!(
        &c.view.depth_gt.data[56..64],
        &[711.0, 710.0, 709.0, 708.0, 707.0, 706.0, 705.0, 704.0]
    );
    // mask is x % 3 == 0 at source columns 11..4: 9 and 6 are multiples of 3.
    assert_eq!(&c.view.mask.data[0..8], &[0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
    // image channel 2, row 1: 20000 + 100 + (11..4), times 1e-6.
    let want: Vec<f32> = (4..12).rev().map(|x| (20100 + x) as f32 * 1e-6).collect();
    assert_eq!(&c.view.image.data[2 * 64 + 8..2 * 64 + 16], want.as_slice());
    // stage-1 depth: half-size columns 2..6 mirrored, row 3 = 1300 + (5, 4, 3, 2).
    assert_eq!(c.view.depth_stage1.shape, [4, 4]);
    assert_eq!(&c.view.depth_stage1.data[12..16], &[1305.0, 1304.0, 1303.0, 1302.0]);
    // Nearest 2x upsampling commutes with the mirror: up2(flip(half)) == flip(up2(half)).
    let up = |half: &[f32], w2: usize, y: usize, x: usize| half[(y / 2) * w2 + x / 2];
    let plain = crop_at(&view, 0, 4, 8, 8, false).unwrap();
    for y in 0..8 {
        for x in 0..8 {
            assert_eq!(
                up(&c.view.depth_stage1.data, 4, y, x),
                up(&plain.view.depth_stage1.data, 4, y, 7 - x)
            );
            assert_eq!(c.view.depth_gt.data[y * 8 + x], plain.view.depth_gt.data[y * 8 + 7 - x]);
        }
    }
    // Flipping twice is the identity.
    let twice = crop_at(&c.view, 0, 0, 8, 8, true).unwrap();
    assert_eq!(twice.view, plain.view);
    println!("flip checks passed on the 8x16 hand-made view");
}

#[test]
fn batches_stack_in_order_with_ranges() {
    let a = coded_view(16, 24);
    let mut b = coded_view(16, 24);
    b.depth_min = 100.0;
    b.depth_max = 600.0;
    let ca = crop_at(&a, 0, 0, 8, 16, false).unwrap();
    let cb = crop_at(&b, 8, 8, 8, 16, true).unwrap();
    let batch: Batch = stack_batch(&[ca.clone(), cb.clone()]);
    assert_eq!(batch.len(), 2);
    assert_eq!(batch.image.shape, [2, 3, 8, 16]);
    assert_eq!(batch.depth_stage1.shape, [2, 4, 8]);
    assert_eq!(batch.depth_gt.shape, [2, 8, 16]);
    assert_eq!(batch.mask.shape, [2, 8, 16]);
    assert_eq!(&batch.image.data[3 * 128..], cb.view.image.data.as_slice());
    assert_eq!(&batch.depth_gt.data[..128], ca.view.depth_gt.data.as_slice());
    assert_eq!(&batch.depth_stage1.data[32..], cb.view.depth_stage1.data.as_slice());
    assert_eq!(batch.range, [[-1.0, 9001.0], [100.0, 500.0]]);
    assert_eq!(batch.range_flat(), [-1.0, 9001.0, 100.0, 500.0]);

    // sample_batch is deterministic in the generator's state.
    let views = [a, b];
    let x = sample_batch(&views, 4, 8, 8, true, &mut Rng::new(9)).unwrap();
    let y = sample_batch(&views, 4, 8, 8, true, &mut Rng::new(9)).unwrap();
    assert_eq!(x, y);
    let e = sample_batch(&views, 4, 8, 32, true, &mut Rng::new(9)).unwrap_err().to_string();
    assert!(e.contains("8x32"), "{e}");
    println!("batch of 2 stacked, sample_batch deterministic");
}

#[test]
#[should_panic(expected = "crop 1 is 8x8 but crop 0 is 8x16")]
fn stack_batch_refuses_mixed_sizes() {
    let v = coded_view(16, 24);
    stack_batch(&[crop_at(&v, 0, 0, 8, 16, false).unwrap(), crop_at(&v, 0, 0, 8, 8, false).unwrap()]);
}

#[test]
fn unit_scale_maps_the_range_to_500_and_keeps_normalised_depth() {
    let f = depth_scale_for(425.0, 935.0);
    println!(
        "DTU-like range 425..935 mm: factor {f}; temple 490.55..655.51 mm: {}",
        depth_scale_for(490.55, 655.507)
    );
    assert!((f - 500.0 / 510.0).abs() < 1e-6);
    let mut view = coded_view(8, 16);
    view.depth_min = 0.47;
    view.depth_max = 0.69;
    let before = view.clone();
    let (scaled, s) = view.into_training_units().unwrap();
    assert!(((scaled.depth_max - scaled.depth_min) - 500.0).abs() < 1e-3);
    assert_eq!(scaled.mask, before.mask);
    assert_eq!(scaled.image, before.image);
    // The head's input, (D - dmin) / (dmax - dmin), does not change (to f32 round-off).
    let norm = |v: &TrainView, d: f32| (d - v.depth_min) / (v.depth_max - v.depth_min);
    let mut worst = 0f32;
    for (a, b) in before.depth_stage1.data.iter().zip(&scaled.depth_stage1.data) {
        let (na, nb) = (norm(&before, *a), norm(&scaled, *b));
        worst = worst.max((na - nb).abs() / na.abs().max(1.0));
    }
    println!("largest relative change of the normalised depth: {worst:.2e} (tolerance 1e-5)");
    assert!(worst < 1e-5);
    assert!((s.to_scene(s.to_training(0.5)) - 0.5).abs() < 1e-7);
    assert_eq!(UnitScale::identity().to_training(3.0), 3.0);
    let e = UnitScale::for_range(2.0, 2.0).unwrap_err().to_string();
    assert!(e.contains("depth_min < depth_max"), "{e}");
}
