//! `ddlmvs train --full` (issue 19) on a small synthetic scene: a stopped run
//! resumes bit for bit, `--freeze` keeps exactly what it names, the loss falls and
//! validation scores the current model, and bad options are refused with a message. (Parity of the step itself: tests/train_step_full.rs.)

mod common;
use std::path::{Path, PathBuf};

use common::gpu;
use ddlmvs::io::safetensors_io::load_safetensors;
use ddlmvs::synth::{SynthParams, render_scene};
use ddlmvs::train::full_trainer::Freeze;
use ddlmvs::train::loss::LossConfig;
use ddlmvs::train::trainer::{Event, TrainOptions, train_on};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-train-full-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 4-view 128x96 synthetic scene with ground truth in `dir/scene`.
fn scene(dir: &Path) -> PathBuf {
    let params = SynthParams {
        seed: 3,
        views: 4,
        width: 128,
        height: 96,
        lighting_changes: false,
        ..Default::default()
    };
    let p = dir.join("scene");
    render_scene(&gpu(), &params).unwrap().write_mvsnet(&p).unwrap();
    p
}

/// Two crops of 64x96 per step with 2 source views, the bundled whole network.
fn options(scene: &Path, out: PathBuf, steps: u64, freeze: Freeze) -> TrainOptions {
    TrainOptions {
        scenes: vec![scene.to_path_buf()],
        real: Vec::new(),
        real_share: 0.5,
        val: Vec::new(),
        weights: None,
        out,
        steps,
        batch: 2,
        crop: (64, 96),
        lr: 1e-3,
        lr_milestones: vec![2],
        seed: 11,
        resume: None,
        src_views: 2,
        val_every: 1000,
        checkpoint_every: 2,
        keep_checkpoints: 2,
        flip: false,
        loss: LossConfig::default(),
        full: Some(freeze),
    }
}

fn quiet(_: Event) {}

fn bits(path: &Path) -> Vec<(String, Vec<u32>)> {
    let sd = load_safetensors(path).unwrap();
    sd.into_vec()
        .into_iter()
        .map(|(k, t)| (k, t.data.iter().map(|v| v.to_bits()).collect()))
        .collect()
}

/// 4 steps in one go = 2 steps, stop, resume to 4, to the bit (the learning rate
/// halves after step 2, across the stop): weights, running statistics, the loss log.
#[test]
fn train_full_resumes_bit_for_bit() {
    let dir = scratch("resume");
    let sc = scene(&dir);
    let t = std::time::Instant::now();
    let one = train_on(&gpu(), &options(&sc, dir.join("one"), 4, Freeze::Nothing), &mut quiet).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let two = dir.join("two");
    train_on(&gpu(), &options(&sc, two.clone(), 2, Freeze::Nothing), &mut quiet).unwrap();
    let mut o = options(&sc, two.clone(), 4, Freeze::Nothing);
    o.resume = Some(two.clone());
    let two_w = train_on(&gpu(), &o, &mut quiet).unwrap();
    let (a, b) = (bits(&one), bits(&two_w));
    let differ: Vec<&String> = a.iter().zip(&b).filter(|(x, y)| x != y).map(|(x, _)| &x.0).collect();
    let log = std::fs::read_to_string(two.join("loss.jsonl")).unwrap();
    println!(
        "4 whole-network steps in one go ({secs:.1} s) vs 2 + resumed 2: {} tensors, {} differ (required: 0); {} loss lines",
        a.len(),
        differ.len(),
        log.lines().count()
    );
    assert_eq!(a.len(), b.len());
    assert!(differ.is_empty(), "tensors differ after resuming: {differ:?}");
    assert_eq!(log.lines().count(), 4, "one loss line per step across the resume");
    // `convert` makes the same model of the last checkpoint
    let model = dir.join("converted.safetensors");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
        .arg("convert")
        .arg(two.join("ckpt_00000004.safetensors"))
        .arg(&model)
        .output()
        .expect("run ddlmvs convert");
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let converted: std::collections::BTreeMap<_, _> = bits(&model).into_iter().collect();
    let same = b.iter().filter(|(k, v)| converted.get(k) == Some(v)).count();
    println!(
        "convert of the step-4 checkpoint: {same} of {} tensors of the run's model to the bit",
        b.len()
    );
    assert_eq!(same, b.len());
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `--freeze featurenet` FeatureNet's tensors (learnable and running statistics)
/// keep their bits and the stages' and the head's move; with `--freeze backbone` only the head's move.
#[test]
fn train_full_freeze_keeps_what_it_names() {
    let dir = scratch("freeze");
    let sc = scene(&dir);
    let w0: std::collections::BTreeMap<String, Vec<u32>> = ddlmvs::model::Weights::bundled_ddl()
        .unwrap()
        .tensors
        .into_iter()
        .map(|(k, t)| (k, t.data.iter().map(|v| v.to_bits()).collect()))
        .collect();
    for (freeze, what) in [(Freeze::FeatureNet, "featurenet"), (Freeze::Backbone, "backbone")] {
        let out = train_on(&gpu(), &options(&sc, dir.join(what), 1, freeze), &mut quiet).unwrap();
        let moved = |prefix: &str, running: bool| -> (usize, usize) {
            let kind = |k: &str| k.contains("running_") == running;
            let got: Vec<_> = bits(&out).into_iter().filter(|(k, _)| k.starts_with(prefix) && kind(k)).collect();
            (got.iter().filter(|(k, v)| w0.get(k) != Some(v)).count(), got.len())
        };
        let (f, s, h) = (moved("feature.", false), moved("patchmatch_", false), moved("upsample_net.", false));
        let (fr, sr) = (moved("feature.", true), moved("patchmatch_", true));
        println!(
            "--freeze {what}: tensors moved of FeatureNet {}/{} (running statistics {}/{}), the stages {}/{} ({}/{}), the head {}/{}",
            f.0, f.1, fr.0, fr.1, s.0, s.1, sr.0, sr.1, h.0, h.1
        );
        assert_eq!((f.0, fr.0), (0, 0), "FeatureNet moved under --freeze {what}");
        assert!(h.0 > 0, "the head should learn");
        match freeze {
            Freeze::Backbone => assert_eq!((s.0, sr.0), (0, 0), "the stages moved under --freeze backbone"),
            _ => assert!(s.0 > 0 && sr.0 > 0, "the stages should learn under --freeze featurenet"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A crop that is not a multiple of 16 and a single source view are refused before
/// anything runs, each naming the option; a validation folder that is no scene, naming it.
#[test]
fn train_full_refuses_bad_options() {
    let dir = scratch("bad");
    let base = options(&dir, dir.join("run"), 1, Freeze::Nothing);
    let cases: [(&str, TrainOptions, &str); 3] = [
        (
            "crop 72x96",
            TrainOptions {
                crop: (72, 96),
                ..base.clone()
            },
            "multiples of 16",
        ),
        (
            "one source view",
            TrainOptions {
                src_views: 1,
                ..base.clone()
            },
            "--src-views",
        ),
        (
            "a validation folder that is no scene",
            TrainOptions {
                scenes: vec![scene(&dir)],
                val: vec![dir.join("nothing")],
                ..base.clone()
            },
            "nothing: not a scene folder",
        ),
    ];
    for (what, o, want) in cases {
        let e = train_on(&gpu(), &o, &mut quiet).unwrap_err().to_string();
        println!("{what}: {e}");
        assert!(e.contains(want), "{e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Over-fitting the scene's four views (whole-image crops, one a step): the whole
/// loss falls, every part of the network learning (the mean of steps 10 to 12 below
/// 90 % of that of steps 1 to 3). Validated on the same views at steps 6 and 12:
/// the whole current model through the engine, PatchmatchNet's figures fixed.
#[test]
fn train_full_loss_falls_on_the_training_views() {
    let dir = scratch("falls");
    let sc = scene(&dir);
    let mut o = options(&sc, dir.join("run"), 12, Freeze::Nothing);
    (o.batch, o.crop, o.src_views, o.lr_milestones, o.checkpoint_every) = (1, (96, 128), 3, vec![], 12);
    (o.val, o.val_every) = (vec![sc.clone()], 6);
    let mut losses = Vec::new();
    train_on(&gpu(), &o, &mut |e| {
        if let Event::Step { terms, .. } = e {
            losses.push(terms.total);
        }
    })
    .unwrap();
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    let (first, last) = (mean(&losses[..3]), mean(&losses[9..]));
    println!(
        "whole loss, mean of steps 1-3 {first:.1}, of steps 10-12 {last:.1} (ratio {:.3}; required below 0.9): {losses:?}",
        last / first
    );
    assert!(last < 0.9 * first);
    let text = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let f = |i: usize, k: &str| lines[i][k].as_f64().unwrap_or(f64::NAN);
    println!("validations: {text}");
    assert_eq!(lines.len(), 2, "a validation at steps 6 and 12");
    assert_eq!((f(0, "step"), f(1, "step"), f(0, "views")), (6.0, 12.0, 4.0));
    assert!(f(0, "ddl_mae").is_finite() && f(0, "scene_mae_ratio") > 0.0, "finite figures");
    assert_eq!(f(0, "pm_mae"), f(1, "pm_mae"), "PatchmatchNet's figures are computed once");
    assert_ne!(f(0, "ddl_mae"), f(1, "ddl_mae"), "the validated model is the current one");
    let _ = std::fs::remove_dir_all(&dir);
}
