//! The backward of the backbone (src/train/stage_train_bwd.rs, issue 19 item 4)
//! against the reference end-to-end step: from the five PatchMatch depth
//! gradients (2 · SmoothL1 against `depth_gt.stage_s` on `mask.stage_s`) back
//! through the three stages and FeatureNet's five view calls, every
//! `feature.*` and `patchmatch_*` gradient against `train.grad.<param>` by
//! relative L2 (the rule: within 5x the tensor's noise floor, never
//! required below 5e-3; the `similarity_net.similarity.bias` gradients, zero in
//! exact arithmetic, by absolute size against the stage's largest gradient). The test is
//! ignored in the suite (70 s); the device's step is held to the same rule by
//! tests/train_step_full.rs.

mod common;

use common::full_step::{self, FullStep, PM_OUTPUTS, assert_meets_reference, rel_l2};
use ddlmvs::train::loss::LossConfig;
use ddlmvs::train::pm_loss::pm_depth_loss_cpu;
use ddlmvs::train::stage_train::{StageTape, all_stage_params, patchmatch_forward_t};
use ddlmvs::train::stage_train_bwd::{featurenet_grads_t, featurenet_named, patchmatch_backward_t};

/// The five depth gradients, in the forward's order.
fn depth_grads(r: &FullStep, tapes: &[StageTape<f32>]) -> Vec<Vec<f32>> {
    let cfg = LossConfig::default();
    PM_OUTPUTS
        .iter()
        .map(|&(s, t)| {
            let gt = r.tensor(&format!("train.input.depth_gt.stage_{s}"));
            let mask = r.tensor(&format!("train.input.mask.stage_{s}"));
            pm_depth_loss_cpu(cfg.huber_beta, cfg.w_depth, &tapes[3 - s].iters[t].depth, &gt, &mask).1
        })
        .collect()
}

/// Every backbone gradient, named (stage 3, 2, 1, then FeatureNet), from the images times `scale`.
fn backbone_grads(r: &FullStep, scale: f32) -> Vec<Vec<(String, Vec<f32>)>> {
    let t0 = std::time::Instant::now();
    let fprm = r.feature_params();
    let ftapes = r.feature_tapes(&fprm, scale);
    let feats: Vec<[Vec<f32>; 3]> = ftapes.iter().map(|t| t.out.clone()).collect();
    let si = r.stage_inputs();
    let inp = si.batch(&feats);
    let params = all_stage_params::<f32>(&r.weights).expect("stage parameters");
    let tapes = patchmatch_forward_t(&params, &inp).expect("forward");
    let t1 = std::time::Instant::now();
    println!("forward (FeatureNet x5, stages): {:.1} s", (t1 - t0).as_secs_f64());
    let dd = depth_grads(r, &tapes);
    let (sg, dfeat) = patchmatch_backward_t(&params, &inp, &tapes, &dd).expect("backward");
    let fgrad = featurenet_grads_t(&fprm, &ftapes, &dfeat);
    println!("backward: {:.1} s", t1.elapsed().as_secs_f64());
    let mut groups: Vec<Vec<(String, Vec<f32>)>> = sg.iter().map(|g| g.named()).collect();
    groups.push(featurenet_named(&fgrad));
    groups
}

#[test]
#[ignore = "about 70 s alone on a 2-core machine (the f32 twin of a whole step), over the suite's 60 s: cargo nextest run --release --run-ignored all -E 'binary(backbone_grad)'"]
fn backbone_gradients_match_reference_step() {
    let Some(r) = full_step::load() else { return };
    let groups = backbone_grads(&r, 1.0);
    assert_meets_reference(&r, &groups, "cpu twin", 106);
}

/// The twin's own noise floor, as the reference's was measured (images times
/// 1 + 2^-23 only): relative L2 of every gradient between the two runs. Slow
/// (two whole steps), run by hand with `--run-ignored`.
#[test]
#[ignore = "slow: two whole steps; a measurement, not a check"]
fn backbone_gradients_own_noise_floor() {
    let Some(r) = full_step::load() else { return };
    let (a, b) = (backbone_grads(&r, 1.0), backbone_grads(&r, 1.0 + f32::EPSILON));
    for (ga, gb) in a.iter().zip(&b) {
        for ((name, x), (_, y)) in ga.iter().zip(gb) {
            let key = format!("train.grad.{name}");
            let floor = r.floor["rel_l2"][&key].as_f64().unwrap_or(f64::NAN);
            println!("{name:<62} own {:9.3e}  reference floor {floor:9.3e}", rel_l2(y, x));
        }
    }
}
