//! `ddlmvs train-step --full` (issue 19) against the reference end-to-end step of the
//! original code: the whole loss, the five PatchMatch depths and the head's maps, the
//! gradient of every one of the 154 parameters and the learnable tensors after one Adam
//! step, each by relative L2 within 5x its noise floor (never required below 3e-4 for the
//! loss, 1e-3 for outputs and Adam state, 5e-3 for gradients); the `similarity.bias`
//! gradients by absolute size; a gradient the reference has all zero must be all zero.
//! Stage 3's pixel-wise net's five gradients are held to 2e-2: they hang on the
//! view weight's arg-max, which rounding decides where two logits agree to five
//! digits; re-deciding it there moves them by up to 1.74e-2 (docs/training-full.md).
//! Two runs give the same bits.

mod common;

use common::full_step::{self, FullStep, assert_meets_reference, rel_l2};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::io::safetensors_io::load_safetensors;

fn run(tag: &str) -> StateDict {
    let path = |rel: &str| common::fixture(rel).expect("loaded before");
    let out = std::env::temp_dir().join(format!("ddlmvs_train_step_full_{tag}_{}.safetensors", std::process::id()));
    let t0 = std::time::Instant::now();
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
        .args(["train-step", "--full", "--weights"])
        .arg(path(full_step::WEIGHTS))
        .arg("--inputs")
        .arg(path(full_step::STEP))
        .args(["--adam-step", "--out"])
        .arg(&out)
        .output()
        .expect("run ddlmvs");
    let log = String::from_utf8_lossy(&st.stderr);
    println!("{} ({:.1} s)", log.trim(), t0.elapsed().as_secs_f64());
    assert!(st.status.success(), "train-step --full failed: {log}");
    let sd = load_safetensors(&out).expect("read the output");
    let _ = std::fs::remove_file(&out);
    sd
}

/// The loss and every output against the reference; the names out of tolerance.
fn check_outputs(r: &FullStep, got: &StateDict) -> Vec<String> {
    let mut bad = vec![];
    let floor = |n: &str| r.floor["rel_l2"][n].as_f64().unwrap_or(0.0);
    let loss = (got.get("train.loss").expect("train.loss").data[0], r.tensor("train.loss")[0]);
    let (e, tol) = (((loss.0 - loss.1) / loss.1).abs() as f64, (5.0 * floor("train.loss")).max(3e-4));
    println!(
        "train.loss {:.4} against {:.4}: relative {e:.2e} (tolerance {tol:.1e})",
        loss.0, loss.1
    );
    if e > tol {
        bad.push("train.loss".to_string());
    }
    for (name, _) in r.step.iter().filter(|(n, _)| n.starts_with("train.output.")) {
        let ours = got.get(name).unwrap_or_else(|| panic!("{name} not written"));
        let (e, tol) = (rel_l2(&ours.data, &r.tensor(name)), r.output_tolerance(name));
        println!("{name:<44} rel L2 {e:.2e} (tolerance {tol:.1e})");
        if e > tol {
            bad.push(name.to_string());
        }
    }
    bad
}

/// Every tensor after the Adam step (learnable ones, running statistics, batch
/// counters); the names out of tolerance or not written.
fn check_adam(r: &FullStep, got: &StateDict) -> (usize, Vec<String>) {
    let (mut n, mut bad) = (0, vec![]);
    for (name, _) in r.step.iter().filter(|(n, _)| n.starts_with("adam1.")) {
        let floor = r.floor["rel_l2"][name].as_f64().unwrap_or(0.0);
        let Some(t) = got.get(name) else {
            println!("{name}: not written MISS");
            bad.push(name.to_string());
            continue;
        };
        let (e, tol) = (rel_l2(&t.data, &r.tensor(name)), (5.0 * floor).max(1e-3));
        n += 1;
        if e > tol {
            println!("{name}: rel L2 {e:.2e} (tolerance {tol:.1e}) MISS");
            bad.push(name.to_string());
        }
    }
    (n, bad)
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn train_step_full_matches_the_reference_step() {
    let Some(r) = full_step::load() else { return };
    let got = run("a");
    let bad = check_outputs(&r, &got);
    let grads: Vec<(String, Vec<f32>)> = r
        .step
        .iter()
        .filter_map(|(n, _)| n.strip_prefix("train.grad."))
        .map(|n| {
            (
                n.to_string(),
                got.get(&format!("train.grad.{n}"))
                    .unwrap_or_else(|| panic!("{n}: no gradient"))
                    .data
                    .clone(),
            )
        })
        .collect();
    let zero: Vec<&String> = grads
        .iter()
        .filter(|(n, g)| r.tensor(&format!("train.grad.{n}")).iter().all(|&x| x == 0.0) && g.iter().any(|&x| x != 0.0))
        .map(|(n, _)| n)
        .collect();
    println!("gradients all zero in the reference but not here: {zero:?} (required: none)");
    let groups: Vec<Vec<(String, Vec<f32>)>> = ["upsample_net.", "patchmatch_3.", "patchmatch_2.", "patchmatch_1.", "feature."]
        .iter()
        .map(|p| grads.iter().filter(|(n, _)| n.starts_with(p)).cloned().collect())
        .collect();
    assert_meets_reference(&r, &groups, "train-step --full", 154);
    let (n, adam_bad) = check_adam(&r, &got);
    println!(
        "adam1: {n} tensors compared (learnable, running statistics, counters), {} missing or beyond tolerance",
        adam_bad.len()
    );
    let again = run("b");
    let same = got.iter().all(|(k, t)| {
        again
            .get(k)
            .is_some_and(|u| u.data.iter().map(|x| x.to_bits()).eq(t.data.iter().map(|x| x.to_bits())))
    });
    println!("two runs same bits: {same}");
    assert!(bad.is_empty(), "loss or outputs out of tolerance: {bad:?}");
    assert!(zero.is_empty(), "gradients that must be zero");
    assert!(adam_bad.is_empty(), "Adam state out of tolerance: {adam_bad:?}");
    assert!(same, "two runs differ");
}

/// Weights that are not a whole network, and an inputs file without the step's
/// tensors, are refused with the file and what is missing.
#[test]
fn train_step_full_refuses_bad_input() {
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/weights");
    let (pm, ddl) = (assets.join("patchmatchnet.safetensors"), assets.join("ddlmvs.safetensors"));
    let out = std::env::temp_dir().join(format!("ddlmvs_train_step_full_bad_{}.safetensors", std::process::id()));
    for (weights, inputs, wants) in [
        (&pm, &ddl, ["patchmatchnet.safetensors", "not a whole DDL-MVS network"]),
        (&ddl, &ddl, ["ddlmvs.safetensors", "train.input.imgs.stage_0"]),
    ] {
        let st = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
            .args(["train-step", "--full", "--weights"])
            .arg(weights)
            .arg("--inputs")
            .arg(inputs)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run ddlmvs");
        let log = String::from_utf8_lossy(&st.stderr);
        println!("{}", log.trim());
        assert!(!st.status.success() && wants.iter().all(|w| log.contains(w)), "{log}");
        assert!(!out.exists(), "nothing written");
    }
}
