//! The train-mode forward of the three PatchMatch stages (src/train/stage_train.rs,
//! issue 19 item 2) against the reference end-to-end step: the device's and the
//! CPU twin's five depth maps from the train-mode FeatureNet's features of the
//! reference's images and the starting weights, by relative L2 (the rule).

mod common;

use common::full_step::{self, FullStep, PM_OUTPUTS, pm_output_name, rel_l2};
use common::train_layers::bits;
use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::nn::featurenet_train::{FeatForward, FeatParams, record_featurenet_forward};
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::train::stage_train::{StageBatch, StageTape, all_stage_params, patchmatch_forward_t};
use ddlmvs::train::stage_train_gpu::{record_patchmatch_forward, upload_stage_params};

/// The five outputs against the reference by relative L2 (printed); the names out of tolerance.
fn against_reference(r: &FullStep, what: &str, depth: &dyn Fn(usize, usize) -> Vec<f32>) -> Vec<String> {
    let mut bad = vec![];
    for (s, t) in PM_OUTPUTS {
        let name = pm_output_name(s, t);
        let (e, tol) = (rel_l2(&depth(s, t), &r.tensor(&name)), r.output_tolerance(&name));
        println!("{what} {name}: rel L2 {e:.3e} (tolerance {tol:.1e})");
        if e > tol {
            bad.push(name);
        }
    }
    bad
}

fn twin_depth(tapes: &[StageTape<f32>], stage: usize, iter: usize) -> Vec<f32> {
    tapes[3 - stage].iters[iter].depth.clone()
}

/// FeatureNet in train mode on the device, one call per view over the batch.
fn gpu_features(g: &Gpu, list: &mut CommandList, r: &FullStep) -> (Vec<[Fmap; 3]>, Vec<Fmap>) {
    let mut flat = Vec::new();
    for t in ddlmvs::nn::featurenet_train::tensors() {
        flat.extend(common::ref_tensor(&r.weights, &t.name));
    }
    let prm = FeatParams::packed(&g.upload(&[flat.len()], &flat).buffer, 0);
    let views = r.shape("train.input.imgs.stage_0")[1];
    let mut images = vec![];
    let feats = (0..views)
        .map(|v| {
            let (img, (b, h, w)) = r.view_images(v);
            images.push(Fmap::upload(g, b, 3, h, w, &img));
            let a = FeatForward {
                image: images.last().unwrap(),
                params: &prm,
                update_running: false,
            };
            record_featurenet_forward(g, list, &a).expect("featurenet").out
        })
        .collect();
    (feats, images)
}

/// The device forward and the CPU twin, both from the device's train-mode
/// FeatureNet (whose twin tests/featurenet_train.rs holds to the GPU), against
/// each other (max |gpu - cpu| / max |cpu| per depth map, tolerance 1e-4) and
/// against the reference (relative L2), and two runs of the list to the bit.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn stage_train_gpu_matches_twin_and_reference_step() {
    let Some(r) = full_step::load() else { return };
    let g = common::gpu();
    let inp = r.stage_inputs();
    let mut list = CommandList::new();
    let (feats, _images) = gpu_features(&g, &mut list, &r);
    let params = upload_stage_params(&g, &r.weights).expect("stage parameters");
    let tapes = record_patchmatch_forward(&g, &mut list, &params, &inp.batch(&feats), false).expect("record");
    let t0 = std::time::Instant::now();
    g.run(&list).expect("run");
    println!("device forward (first run, compiles included): {:.1} s", t0.elapsed().as_secs_f64());
    let read = |s: usize, t: usize| -> Vec<f32> {
        let d = &tapes[3 - s].iters[t].depth;
        d.iter().flat_map(|x| g.read(x).expect("read")).collect()
    };
    let first: Vec<Vec<f32>> = PM_OUTPUTS.iter().map(|&(s, t)| read(s, t)).collect();
    let host: Vec<[Vec<f32>; 3]> = feats
        .iter()
        .map(|f| f.clone().map(|m| m.read(&g).expect("read features")))
        .collect();
    let twin = patchmatch_forward_t(&all_stage_params::<f32>(&r.weights).unwrap(), &inp.batch(&host)).expect("twin");
    let mut worst = 0f32;
    for (k, &(s, t)) in PM_OUTPUTS.iter().enumerate() {
        let (abs, rel) = common::max_diff(&first[k], &twin_depth(&twin, s, t));
        println!(
            "gpu vs twin {}: max |diff| {abs:.3e}, relative {rel:.3e} (tolerance 1e-4)",
            pm_output_name(s, t)
        );
        worst = worst.max(rel);
    }
    let mut bad = against_reference(&r, "gpu", &|s, t| read(s, t));
    bad.extend(against_reference(&r, "cpu twin", &|s, t| twin_depth(&twin, s, t)));
    g.run(&list).expect("second run");
    let same = PM_OUTPUTS
        .iter()
        .enumerate()
        .all(|(k, &(s, t))| bits(&read(s, t)) == bits(&first[k]));
    println!("two runs same bits: {same}");
    assert!(worst <= 1e-4, "gpu vs twin {worst:.3e}");
    assert!(bad.is_empty(), "out of tolerance: {bad:?}");
    assert!(same, "two runs differ");
}

/// Bad input is an `Error::Invalid` naming the tensor: a short projection
/// block, a feature map of the wrong size, a state dict without the stage's tensors.
#[test]
fn stage_train_refuses_bad_input() {
    let (b, views, (h, w)) = (1usize, 2usize, (8usize, 8usize));
    let feat = |c: usize, s: usize| vec![0f32; b * c * (h >> s) * (w >> s)];
    let feats: Vec<[Vec<f32>; 3]> = (0..views).map(|_| [feat(16, 0), feat(32, 1), feat(64, 2)]).collect();
    let proj = vec![0f32; b * views * 16];
    let (dmin, dmax) = ([1.0f32], [2.0f32]);
    let good = StageBatch {
        b,
        views,
        features: &feats,
        proj: [&proj, &proj, &proj],
        depth_min: &dmin,
        depth_max: &dmax,
        jitter: 0.5,
        size1: (h, w),
    };
    let msg = |r: ddlmvs::error::Result<Vec<StageTape<f32>>>| match r {
        Err(ddlmvs::error::Error::Invalid(m)) => m,
        Err(e) => panic!("not Invalid: {e}"),
        Ok(_) => panic!("accepted bad input"),
    };
    let short = &proj[..16];
    let m = msg(patchmatch_forward_t(
        &[],
        &StageBatch {
            proj: [&proj, short, &proj],
            ..good
        },
    ));
    assert!(m.contains("proj.stage_2"), "{m}");
    let mut bad = feats.clone();
    bad[1][0].pop();
    let m = msg(patchmatch_forward_t(&[], &StageBatch { features: &bad, ..good }));
    assert!(m.contains("features[1].stage_1"), "{m}");
    let empty = ddlmvs::io::checkpoint::StateDict::default();
    match all_stage_params::<f32>(&empty) {
        Err(ddlmvs::error::Error::Invalid(m)) => assert!(m.contains("patchmatch_1"), "{m}"),
        _ => panic!("an empty state dict was accepted"),
    }
}
