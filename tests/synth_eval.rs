//! Depth-map metrics on small hand-made maps with known answers, and the
//! directory evaluation on a written synthetic scene.

mod common;

use ddlmvs::eval::{EvalOptions, Thresholds, boundary_mask, evaluate_depth, evaluate_dirs, valid_pixels};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs().max(1.0)
}

/// 6x4 GT: a plane at depth 2 (left 3 columns) and 4 (right 3 columns), one invalid pixel.
fn step_map() -> (Vec<f32>, Vec<bool>) {
    let (w, h) = (6, 4);
    let mut gt = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            gt[y * w + x] = if x < 3 { 2.0 } else { 4.0 };
        }
    }
    let mut mask = vec![true; w * h];
    mask[3 * w] = false; // (0, 3) invalid
    (gt, mask)
}

#[test]
fn boundary_region_of_a_step() {
    let (gt, mask) = step_map();
    let valid = valid_pixels(&gt, Some(&mask));
    let b = boundary_mask(&gt, &valid, 6, 4, 1.0);
    // columns 2 and 3 (|Laplacian| = 2 > 1), plus the invalid pixel's valid neighbours (0,2) and (1,3)
    let mut expected = vec![false; 24];
    for y in 0..4 {
        expected[y * 6 + 2] = true;
        expected[y * 6 + 3] = true;
    }
    expected[2 * 6] = true;
    expected[3 * 6 + 1] = true;
    assert_eq!(b, expected);
    // a higher E leaves only the invalid-neighbour pixels
    let b3 = boundary_mask(&gt, &valid, 6, 4, 2.5);
    assert_eq!(b3.iter().filter(|&&v| v).count(), 2);
    // a slanted plane d = x + 2y has zero Laplacian, also at the border (the cross-border term is left out)
    let ramp: Vec<f32> = (0..24).map(|i| 1.0 + (i % 6) as f32 + 2.0 * (i / 6) as f32).collect();
    let br = boundary_mask(&ramp, &[true; 24], 6, 4, 0.5);
    assert!(br.iter().all(|v| !v));
    println!("boundary masks of a step, a step with a hole and a ramp: as constructed (exact)");
}

#[test]
fn metrics_with_known_answers() {
    let (gt, mask) = step_map();
    let t = Thresholds {
        threshold: 0.25,
        edge_threshold: 1.0,
    };
    let mut pred = gt.clone();
    // errors: +0.5 at (0,0) [smooth], -0.1 at (4,1) [smooth], +1.0 at (2,1) [boundary], no prediction at (5,2) and (3,2)
    pred[0] += 0.5;
    pred[6 + 4] -= 0.1;
    pred[6 + 2] += 1.0;
    pred[2 * 6 + 5] = f32::NAN;
    pred[2 * 6 + 3] = 0.0;
    pred[3 * 6] = 123.0; // invalid GT: ignored
    let m = evaluate_depth(&pred, &gt, Some(&mask), 6, 4, &t);
    assert_eq!(m.valid, 23);
    assert_eq!(m.predicted, 21);
    assert_eq!(m.boundary_valid, 10);
    assert_eq!(m.boundary_predicted, 9);
    assert!(close(m.coverage(), 21.0 / 23.0));
    let e = [0.5f64, (4.0f32 - (4.0f32 - 0.1)) as f64, 1.0];
    assert!(close(m.mae(), (e[0] + e[1] + e[2]) / 21.0), "mae {}", m.mae());
    assert!(close(m.ratio_above(), 2.0 / 21.0));
    assert!(close(m.boundary_mae(), 1.0 / 9.0));
    assert!(close(m.smooth_mae(), (e[0] + e[1]) / 12.0));
    assert!(close(m.boundary_ratio_above(), 1.0 / 9.0));
    assert!(close(m.smooth_ratio_above(), 1.0 / 12.0));
    // a perfect prediction
    let p = evaluate_depth(&gt, &gt, Some(&mask), 6, 4, &t);
    assert_eq!((p.mae(), p.ratio_above(), p.coverage()), (0.0, 0.0, 1.0));
    // no mask: the invalid pixel counts (its GT is 2 > 0)
    let q = evaluate_depth(&gt, &gt, None, 6, 4, &t);
    assert_eq!(q.valid, 24);
    // defaults scale with the range
    let d = Thresholds::for_range(4.0, 10.0);
    assert!((d.threshold - 0.03).abs() < 1e-6 && (d.edge_threshold - 0.06).abs() < 1e-6);
    println!(
        "hand-made 6x4 map: MAE {:.6}, >T {:.4}, MAE boundary {:.6} / smooth {:.6}, coverage {:.4}: equal to the hand computation to 1e-9",
        m.mae(),
        m.ratio_above(),
        m.boundary_mae(),
        m.smooth_mae(),
        m.coverage()
    );
}

#[test]
fn directory_evaluation_of_a_synthetic_scene() {
    let gpu = common::gpu();
    let p = ddlmvs::synth::SynthParams {
        seed: 9,
        views: 2,
        width: 64,
        height: 48,
        lighting_changes: false,
        ..Default::default()
    };
    let s = ddlmvs::synth::render_scene(&gpu, &p).unwrap();
    let dir = std::env::temp_dir().join(format!("ddlmvs_synth_eval_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    s.write_mvsnet(&dir).unwrap();
    // prediction: GT of view 0 shifted by +0.1 everywhere it is valid, none for view 1
    let pred = dir.join("pred");
    std::fs::create_dir_all(pred.join("depth_est")).unwrap();
    let shifted: Vec<f32> = s.depths[0].iter().map(|d| if *d > 0.0 { d + 0.1 } else { 0.0 }).collect();
    ddlmvs::io::pfm::write_pfm(&pred.join("depth_est/00000000.pfm"), 64, 48, &shifted).unwrap();
    let r = evaluate_dirs(
        &pred,
        &dir,
        &EvalOptions {
            threshold: Some(0.05),
            edge_threshold: None,
        },
    )
    .unwrap();
    assert_eq!(r.views.len(), 1);
    assert_eq!(r.missing, vec![1]);
    let m = &r.total;
    assert!((m.mae() - 0.1).abs() < 1e-5, "{}", m.mae());
    assert_eq!(m.ratio_above(), 1.0);
    assert_eq!(m.coverage(), 1.0);
    let c = &s.cameras[0];
    assert!((r.views[0].thresholds.edge_threshold - 0.01 * (c.depth_max - c.depth_min)).abs() < 1e-6);
    let json = r.json();
    assert!(json.contains("\"missing\": [1]") && json.contains("\"mae\": 0.1"));
    println!("{}", r.table());
    std::fs::remove_dir_all(&dir).unwrap();
}
