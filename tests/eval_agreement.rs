//! Multi-view agreement (issue 18's measure for scenes without ground truth): on a
//! synthetic scene, the true depth maps agree across views on most pixels, and maps
//! each scaled by a different few per cent agree nowhere.

mod common;

use std::path::Path;

use ddlmvs::eval::agreement::{AgreementParams, agreement_table, pooled_share, view_agreement};
use ddlmvs::io::pfm::write_pfm;
use ddlmvs::io::scene::Scene;
use ddlmvs::synth::{SynthParams, render_scene};

/// Writes `depths[v] * scale(v)` as a prediction folder with unit confidence.
fn write_prediction(dir: &Path, depths: &[Vec<f32>], (w, h): (usize, usize), scale: impl Fn(usize) -> f32) {
    for sub in ["depth_est", "confidence"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    for (v, d) in depths.iter().enumerate() {
        let scaled: Vec<f32> = d.iter().map(|x| x * scale(v)).collect();
        write_pfm(&dir.join(format!("depth_est/{v:08}.pfm")), w, h, &scaled).unwrap();
        write_pfm(&dir.join(format!("confidence/{v:08}.pfm")), w, h, &vec![1.0; w * h]).unwrap();
    }
}

/// Tolerances: the true maps agree on at least 50 % of the pixels pooled (every pixel the
/// scene renders has a true depth; what fails is what two sources do not see); maps scaled
/// by 1 + 3 % per view index (every pair at least 3 % apart, three times the 1 % threshold)
/// on at most 1 %.
#[test]
fn true_depths_agree_and_inconsistent_ones_do_not() {
    let root = common::fresh_dir("agreement");
    let (w, h) = (160, 120);
    let params = SynthParams {
        seed: 21,
        views: 5,
        width: w,
        height: h,
        ..Default::default()
    };
    let s = render_scene(&common::gpu(), &params).unwrap();
    s.write_mvsnet(&root.join("scene")).unwrap();
    let scene = Scene::open(&root.join("scene")).unwrap();
    write_prediction(&root.join("true"), &s.depths, (w, h), |_| 1.0);
    write_prediction(&root.join("scaled"), &s.depths, (w, h), |v| 1.0 + 0.03 * v as f32);
    let p = AgreementParams::default();
    let truth = view_agreement(None, &scene, &root.join("true"), &p).unwrap();
    let scaled = view_agreement(None, &scene, &root.join("scaled"), &p).unwrap();
    print!("{}", agreement_table(&["true", "scaled"], &[truth.clone(), scaled.clone()]));
    let (a, b) = (pooled_share(&truth), pooled_share(&scaled));
    println!("pooled agreement: true maps {:.1} %, scaled maps {:.2} %", 100.0 * a, 100.0 * b);
    assert_eq!(truth.len(), 5);
    assert!(a >= 0.5 && b <= 0.01);
    let none = AgreementParams {
        min_others: 0,
        ..Default::default()
    };
    let err = view_agreement(None, &scene, &root.join("true"), &none).unwrap_err().to_string();
    println!("{err}");
    assert!(err.contains("--agreement 0"), "{err}");
}
