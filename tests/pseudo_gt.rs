//! Pseudo ground truth (issue 18, self-training): on a synthetic scene whose truth is known,
//! the depths three views agree on cover much of each view and are more accurate than the
//! backbone's whole map, and the written scene is one `train --real` reads.

mod common;

use ddlmvs::cli::infer::{plan_views, run_plan};
use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::Weights;
use ddlmvs::synth::{SynthParams, render_scene};
use ddlmvs::train::pseudo::{PseudoParams, write_pseudo_ground_truth};

/// Tolerances: at least 40 % of the valid pixels get pseudo ground truth (measured 52.9 % on
/// 6 views of 320×240), and its MAE against the truth is at most 0.5× the backbone's MAE over
/// all valid pixels (measured 0.24×).
#[test]
fn pseudo_ground_truth_is_the_accurate_part_of_the_backbone_depth() {
    let root = common::fresh_dir("pseudo");
    let (width, height) = (320, 240);
    let s = render_scene(
        &common::gpu(),
        &SynthParams {
            seed: 21,
            views: 6,
            width,
            height,
            ..Default::default()
        },
    )
    .unwrap();
    s.write_mvsnet(&root.join("scene")).unwrap();
    let scene = Scene::open(&root.join("scene")).unwrap();
    let w = Weights::load_for_head(None, None).unwrap();
    let e = Engine::with_gpu(common::gpu(), &w, EngineConfig::default()).unwrap();
    let plan = plan_views(&scene, None, 4).unwrap();
    run_plan(&e, &scene, &plan, None, &root.join("pm"), false).unwrap();
    let out = root.join("pseudo");
    let summary = write_pseudo_ground_truth(Some(common::gpu()), &scene, &root.join("pm"), &out, &PseudoParams::default()).unwrap();
    println!("{summary}");
    assert_eq!(summary.views.len(), 6);
    let (mut pm_err, mut pm_n, mut ps_err, mut ps_n) = (0f64, 0usize, 0f64, 0usize);
    for v in 0..6 {
        let (_, _, pm) = read_pfm(&root.join(format!("pm/depth_est/{v:08}.pfm"))).unwrap();
        let (_, _, ps) = read_pfm(&out.join(format!("depth_gt/{v:08}.pfm"))).unwrap();
        let mask = image::open(out.join(format!("mask/{v:08}.png"))).unwrap().to_luma8();
        for (i, (&g, &m)) in s.depths[v].iter().zip(&s.masks[v]).enumerate() {
            if !m {
                continue;
            }
            pm_err += (pm[i] - g).abs() as f64;
            pm_n += 1;
            if mask.as_raw()[i] == 255 {
                assert!(ps[i] > 0.0, "view {v}: masked pixel {i} has no depth");
                ps_err += (ps[i] - g).abs() as f64;
                ps_n += 1;
            }
        }
    }
    let (pm_mae, ps_mae, cover) = (pm_err / pm_n as f64, ps_err / ps_n as f64, ps_n as f64 / pm_n as f64);
    println!(
        "backbone MAE {pm_mae:.4} on all valid pixels; pseudo ground truth on {:.1} % of them, MAE {ps_mae:.4} ({:.2}x)",
        100.0 * cover,
        ps_mae / pm_mae
    );
    assert!(cover >= 0.4 && ps_mae <= 0.5 * pm_mae);
    // the written scene opens like any other and carries every view's camera and the pairs
    let back = Scene::open(&out).unwrap();
    assert_eq!(back.pairs, scene.pairs);
    assert_eq!(
        back.views.iter().map(|v| v.camera).collect::<Vec<_>>(),
        scene.views.iter().map(|v| v.camera).collect::<Vec<_>>()
    );
    let bad = write_pseudo_ground_truth(
        None,
        &scene,
        &root.join("pm"),
        &root.join("bad"),
        &PseudoParams {
            min_views: 1,
            ..Default::default()
        },
    );
    assert!(bad.unwrap_err().to_string().contains("--min-views 1"));
    let _ = std::fs::remove_dir_all(&root);
}
