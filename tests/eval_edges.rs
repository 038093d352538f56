//! `eval`'s edge scores (SPEC 7.2 ground truth, precision / recall / F1, the PR curve),
//! `eval --compare`, and the charts they draw. CPU only.

use std::path::Path;

use ddlmvs::cli::eval::precision_recall_chart;
use ddlmvs::eval::compare::{comparison_table, metric_pairs};
use ddlmvs::eval::edges::{EDGE_BINS, EdgeMetrics, edge_ground_truth};
use ddlmvs::eval::{EvalOptions, evaluate_dirs};
use ddlmvs::io::camera::Camera;
use ddlmvs::io::pfm::write_pfm;
use ddlmvs::plot::{Tile, XyChart, colour_ramp, render_panel, render_xy_chart, series_colour};

/// A 12×8 map at 4 m with a step to 6 m from column 6 on, and a 1 m bump at (3, 2).
fn step_map() -> (usize, usize, Vec<f32>) {
    let (w, h) = (12, 8);
    let mut d: Vec<f32> = (0..w * h).map(|i| if i % w >= 6 { 6.0 } else { 4.0 }).collect();
    d[2 * w + 3] += 1.0;
    (w, h, d)
}

#[test]
fn edge_ground_truth_follows_spec_7_2() {
    let (w, h, d) = step_map();
    let e = edge_ground_truth(&d, w, h, 0.5);
    // Expected by the rule, written out: the step flags columns 5 and 6 (second difference 2),
    // the bump flags itself (2), its 4 neighbours (1 each).
    let mut expected = vec![false; w * h];
    for y in 0..h {
        expected[y * w + 5] = true;
        expected[y * w + 6] = true;
    }
    for (x, y) in [(3, 2), (2, 2), (4, 2), (3, 1), (3, 3)] {
        expected[y * w + x] = true;
    }
    let wrong = e.iter().zip(&expected).filter(|(a, b)| a != b).count();
    println!(
        "edge GT: {} pixels flagged, {wrong} differ from the rule written out",
        e.iter().filter(|v| **v).count()
    );
    assert_eq!(wrong, 0);
    // tau = 1.5: the step's columns (|2nd diff| = 2) and the bump's centre (2) stay, its
    // neighbours (1) go; tau = 2.5 leaves nothing.
    let count = |tau: f32| edge_ground_truth(&d, w, h, tau).iter().filter(|v| **v).count();
    assert_eq!(count(1.5), 2 * h + 1);
    assert_eq!(count(2.5), 0);
}

#[test]
fn precision_recall_and_f1_count_exactly() {
    // 4 GT edges with p = 0.9, 0.6, 0.4, 0.1; 6 non-edges with p = 0.7, 0.2 x5; one masked pixel.
    let p = [0.9, 0.6, 0.4, 0.1, 0.7, 0.2, 0.2, 0.2, 0.2, 0.2, 0.99];
    let gt = [true, true, true, true, false, false, false, false, false, false, true];
    let mut valid = [true; 11];
    valid[10] = false;
    let m = EdgeMetrics::of_view(&p, &gt, &valid);
    let s = m.score();
    println!("at 0.5: precision {} recall {} F1 {}", s.precision, s.recall, s.f1);
    assert_eq!((s.true_positives, s.false_positives, s.false_negatives), (2, 1, 2));
    assert!((s.precision - 2.0 / 3.0).abs() < 1e-12 && (s.recall - 0.5).abs() < 1e-12);
    assert!((s.f1 - 4.0 / 7.0).abs() < 1e-12, "F1 {}", s.f1);
    assert_eq!(m.pixels(), 10);
    // Thresholds are exact at multiples of 0.01: 0.4 counts itself as an edge.
    let s40 = m.score_at_bin(40);
    assert_eq!((s40.true_positives, s40.false_positives), (3, 1));
    // Pooling adds counts.
    let mut two = m.clone();
    two.merge(&m);
    assert_eq!(two.score().true_positives, 4);
    // The curve runs from high recall to low and is made of valid points.
    let c = m.pr_curve();
    assert!(c.windows(2).all(|w| w[0].0 >= w[1].0), "recall must not rise with the threshold");
    assert!(c.iter().all(|(r, p)| (0.0..=1.0).contains(r) && (0.0..=1.0).contains(p)));
    assert_eq!(EDGE_BINS, 100);
    let best = m.best_f1();
    println!("best F1 {} at {}", best.f1, best.threshold);
    assert!(best.f1 >= s.f1);
}

fn write_view(dir: &Path, id: u32, w: usize, h: usize, depth: &[f32], edge: Option<&[f32]>) {
    for sub in ["depth_est", "edge"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    write_pfm(&dir.join("depth_est").join(format!("{id:08}.pfm")), w, h, depth).unwrap();
    if let Some(e) = edge {
        write_pfm(&dir.join("edge").join(format!("{id:08}.pfm")), w, h, e).unwrap();
    }
}

#[test]
fn eval_scores_edge_maps_and_compares_two_predictions() {
    let root = std::env::temp_dir().join(format!("ddlmvs_eval_edges_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (w, h, gt) = step_map();
    let scene = root.join("scene");
    for sub in ["depth_gt", "cams"] {
        std::fs::create_dir_all(scene.join(sub)).unwrap();
    }
    write_pfm(&scene.join("depth_gt/00000000.pfm"), w, h, &gt).unwrap();
    let cam = Camera {
        extrinsic: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        intrinsic: [[100.0, 0.0, 6.0], [0.0, 100.0, 4.0], [0.0, 0.0, 1.0]],
        depth_min: 3.0,
        depth_max: 53.0, // range 50: tau = 0.5
    };
    std::fs::write(scene.join("cams/00000000_cam.txt"), ddlmvs::synth::cam_text(&cam)).unwrap();
    // A: off by 0.2 everywhere, no edge map; B: exact, an edge map equal to the GT edges.
    let a: Vec<f32> = gt.iter().map(|v| v + 0.2).collect();
    let gt_edge = edge_ground_truth(&gt, w, h, 0.5);
    let e: Vec<f32> = gt_edge.iter().map(|&b| if b { 0.8 } else { 0.1 }).collect();
    write_view(&root.join("a"), 0, w, h, &a, None);
    write_view(&root.join("b"), 0, w, h, &gt, Some(&e));
    let ra = evaluate_dirs(&root.join("a"), &scene, &EvalOptions::default()).unwrap();
    let rb = evaluate_dirs(&root.join("b"), &scene, &EvalOptions::default()).unwrap();
    assert!(ra.edges.is_none(), "A has no edge map");
    let eb = rb.edges.as_ref().expect("B's edge map is scored");
    println!(
        "B edge F1 {} over {} pixels; MAE A {} B {}",
        eb.score().f1,
        eb.pixels(),
        ra.total.mae(),
        rb.total.mae()
    );
    assert_eq!(eb.score().f1, 1.0, "an edge map equal to the GT edges scores F1 = 1");
    assert!((ra.total.mae() - 0.2).abs() < 1e-6 && rb.total.mae() == 0.0);
    let pairs = metric_pairs(&ra.total, &rb.total, None, rb.edges.as_ref());
    let mae = pairs.iter().find(|p| p.name == "MAE").unwrap();
    assert!(
        mae.b_better() && (mae.change_pct() + 100.0).abs() < 1e-6,
        "MAE change {}",
        mae.change_pct()
    );
    let t = comparison_table(["A", "B"], &ra, &rb);
    println!("{t}");
    assert!(t.contains("-100.0 %"), "the table shows B's MAE change");
    assert!(rb.json().contains("\"pr_curve_recall_precision\""));
    assert!(rb.table().contains("edge map vs GT discontinuities"));
    // A wrong-sized edge map is an error naming the file.
    write_pfm(&root.join("b/edge/00000000.pfm"), 3, 2, &[0.0; 6]).unwrap();
    let err = evaluate_dirs(&root.join("b"), &scene, &EvalOptions::default())
        .unwrap_err()
        .to_string();
    println!("{err}");
    assert!(err.contains("00000000.pfm") && err.contains("3x2"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn xy_chart_and_panel_draw_what_they_are_given() {
    let chart = precision_recall_chart("PR", "recall");
    let line: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64 / 10.0, 1.0 - i as f64 / 10.0)).collect();
    let px = render_xy_chart(&chart, &[("line", &line)], 400, 300).unwrap();
    let ink = px.chunks(3).filter(|p| *p == series_colour(0)).count();
    println!("series pixels: {ink}");
    assert!(ink > 300, "the diagonal must be drawn ({ink} pixels)");
    assert!(
        render_xy_chart(
            &XyChart {
                x_range: (1.0, 1.0),
                ..chart
            },
            &[],
            400,
            300
        )
        .is_err()
    );
    let rgb = vec![200u8; 3 * 4 * 3];
    let (w, h, p) = render_panel(
        "t",
        &[
            Tile {
                caption: "a",
                width: 4,
                height: 3,
                rgb: &rgb,
            },
            Tile {
                caption: "b",
                width: 4,
                height: 3,
                rgb: &rgb,
            },
        ],
        2,
        2,
    )
    .unwrap();
    assert_eq!(p.len(), 3 * w * h);
    assert!(
        p.chunks(3).filter(|c| *c == [200, 200, 200]).count() >= 2 * 4 * 3 * 4,
        "both tiles drawn at scale 2"
    );
    assert!(
        render_panel(
            "t",
            &[Tile {
                caption: "a",
                width: 4,
                height: 3,
                rgb: &rgb[..9]
            }],
            1,
            1
        )
        .is_err()
    );
    assert_eq!(colour_ramp(f32::NAN), [0, 0, 0]);
    assert_ne!(colour_ramp(0.0), colour_ramp(1.0));
}
