//! Posed images without a sparse model (issue 21): `transforms.json` folders and MVSNet
//! cams without depth ranges or `pair.txt`. A synthetic scene written both ways gives the
//! same cameras and depth maps when ranges and pairs are given, and close ones when they are
//! derived from the cameras ([`ddlmvs::io::posed`]); bad files get errors naming them.

mod common;

use std::path::{Path, PathBuf};

use ddlmvs::cli::infer::run_plan;
use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::scene::Scene;
use ddlmvs::io::{posed, transforms};
use ddlmvs::model::Weights;
use ddlmvs::synth::{SynthParams, SynthScene, render_scene};

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-posed-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn synth(seed: u64, root: &Path) -> SynthScene {
    let p = SynthParams {
        seed,
        views: 8,
        width: 320,
        height: 240,
        lighting_changes: false,
        ..Default::default()
    };
    let s = render_scene(&common::gpu(), &p).unwrap();
    s.write_mvsnet(root).unwrap();
    s
}

/// The `q` quantile of a view's valid ground-truth depths.
fn gt_quantile(s: &SynthScene, v: usize, q: f64) -> f64 {
    let mut d: Vec<f32> = s.depths[v].iter().zip(&s.masks[v]).filter(|(_, m)| **m).map(|(d, _)| *d).collect();
    d.sort_by(f32::total_cmp);
    d[((d.len() as f64 * q) as usize).min(d.len() - 1)] as f64
}

/// Derived ranges hold the surface the view sees, and derived sources overlap pair.txt's.
/// Seed 3 (seed 11 was measured too when the thresholds were set). Tolerances: the range must hold the 2nd..98th percentile of the true depths and be at most
/// 1.6× the true 1..99 % span (measured: 1.11–1.35×); at least 3 of the 4 best derived sources among pair.txt's best 5.
#[test]
fn derived_ranges_hold_the_true_depths_and_sources_match_pair_txt() {
    // one seed in CI; seed 11 gave the same picture (all 8 views inside, widths 1.11-1.25x)
    for seed in [3] {
        let root = dir(&format!("derive{seed}"));
        let s = synth(seed, &root);
        let scene = Scene::open(&root).unwrap();
        // derive() searches inside a given range: strip the ranges to test the derivation itself
        let mut bare = scene.views.clone();
        for v in &mut bare {
            (v.camera.depth_min, v.camera.depth_max) = (0.0, 0.0);
        }
        let derived = posed::derive(&bare, |_, _| ()).unwrap();
        for (v, d) in derived.iter().enumerate() {
            let (lo, hi) = d.range.expect("a range");
            let (g2, g98) = (gt_quantile(&s, v, 0.02), gt_quantile(&s, v, 0.98));
            let span = gt_quantile(&s, v, 0.99) - gt_quantile(&s, v, 0.01);
            let best: Vec<u32> = d.sources.iter().take(4).map(|s| s.0).collect();
            let want: Vec<u32> = scene.pairs[v].1.iter().take(5).copied().collect();
            let shared = best.iter().filter(|b| want.contains(b)).count();
            println!(
                "seed {seed} view {v}: derived {lo:.3}..{hi:.3} ({} points), true 2..98 % {g2:.3}..{g98:.3}, width {:.2}x the true span; \
                 sources {best:?} vs pair.txt {want:?} ({shared} shared)",
                d.points,
                (hi - lo) / span
            );
            assert!(lo <= g2 && hi >= g98, "view {v}: {lo}..{hi} misses {g2}..{g98}");
            assert!(hi - lo <= 1.6 * span, "view {v}: range {lo}..{hi} is too wide for span {span}");
            assert!(shared >= 3, "view {v}: sources {best:?} vs {want:?}");
        }
        // the same folder as MVSNet cams without depth ranges and without pair.txt
        std::fs::remove_file(root.join("pair.txt")).unwrap();
        for v in &scene.views {
            let text = std::fs::read_to_string(&v.cam_path).unwrap();
            let kept: Vec<&str> = text.trim_end().lines().collect();
            std::fs::write(&v.cam_path, kept[..kept.len() - 1].join("\n")).unwrap();
        }
        let posed = Scene::open(&root).unwrap();
        for (v, d) in posed.views.iter().zip(&derived) {
            let (lo, hi) = d.range.unwrap();
            assert_eq!((v.camera.depth_min, v.camera.depth_max), (lo as f32, hi as f32));
            assert_eq!(posed.sources_of(v.id).unwrap(), d.sources.iter().map(|s| s.0).collect::<Vec<_>>());
        }
        println!("seed {seed}: cams without ranges and no pair.txt open with the derived ranges and sources");
        let _ = std::fs::remove_dir_all(&root);
    }
}

fn infer(scene: &Scene, view: u32, out: &Path) -> Vec<f32> {
    let w = Weights::load_for_head(None, None).unwrap();
    let e = Engine::with_gpu(common::gpu(), &w, EngineConfig::default().with_seed(Some(7))).unwrap();
    let srcs: Vec<u32> = scene.sources_of(view).unwrap().iter().take(2).copied().collect();
    run_plan(&e, scene, &[(view, srcs)], None, out, false).unwrap();
    let name = &scene.view(view).unwrap().name;
    read_pfm(&out.join(format!("depth_est/{name}.pfm"))).unwrap().2
}

fn mae(d: &[f32], s: &SynthScene, v: usize) -> f64 {
    let (mut sum, mut n) = (0f64, 0usize);
    for ((p, g), m) in d.iter().zip(&s.depths[v]).zip(&s.masks[v]) {
        if *m {
            sum += (p - g).abs() as f64;
            n += 1;
        }
    }
    sum / n as f64
}

/// A synthetic scene as `transforms.json` (with depth_range and pair.txt) gives the MVSNet
/// layout's cameras (pose within 2e-6, K and ranges exact) and depth map (mean |diff| under
/// 1e-4 of the range; the pose's float rounding is the only difference). Without ranges and
/// pairs the derived ones give a depth map whose MAE against the truth is within 1.25× (+0.2 %
/// of the depth span) of the given ones'.
#[test]
fn transforms_json_gives_the_mvsnet_depth_maps() {
    let root = dir("tj");
    let s = synth(5, &root.join("mvsnet"));
    let mvs = Scene::open(&root.join("mvsnet")).unwrap();
    transforms::write(&mvs, &root.join("given"), true, true).unwrap();
    transforms::write(&mvs, &root.join("derived"), false, false).unwrap();
    let given = Scene::open(&root.join("given")).unwrap();
    assert!(matches!(given.layout, ddlmvs::io::scene::SceneLayout::Transforms(_)));
    assert_eq!(given.pairs, mvs.pairs);
    let mut pose_err = 0f32;
    for (a, b) in mvs.views.iter().zip(&given.views) {
        assert_eq!(a.camera.intrinsic, b.camera.intrinsic);
        assert_eq!((a.camera.depth_min, a.camera.depth_max), (b.camera.depth_min, b.camera.depth_max));
        for (ra, rb) in a.camera.extrinsic.iter().zip(&b.camera.extrinsic) {
            for (x, y) in ra.iter().zip(rb) {
                pose_err = pose_err.max((x - y).abs());
            }
        }
    }
    println!("largest pose difference after the OpenGL round trip: {pose_err:e}");
    assert!(pose_err <= 2e-6);
    let v = 2;
    let d_mvs = infer(&mvs, v, &root.join("out_mvsnet"));
    let d_given = infer(&given, v, &root.join("out_given"));
    let range = (mvs.views[v as usize].camera.depth_max - mvs.views[v as usize].camera.depth_min) as f64;
    let mean_diff = d_mvs.iter().zip(&d_given).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / d_mvs.len() as f64;
    println!(
        "given ranges and pairs: mean |diff| {mean_diff:.3e} ({:.2e} of the range)",
        mean_diff / range
    );
    assert!(mean_diff <= 1e-4 * range);
    let derived = Scene::open(&root.join("derived")).unwrap();
    for n in &derived.notes {
        println!("note: {n}");
    }
    let d_der = infer(&derived, v, &root.join("out_derived"));
    let span = gt_quantile(&s, v as usize, 0.99) - gt_quantile(&s, v as usize, 0.01);
    let (m_given, m_der) = (mae(&d_given, &s, v as usize), mae(&d_der, &s, v as usize));
    println!(
        "MAE against the truth: given {m_given:.4}, derived {m_der:.4} (ratio {:.3}); derived range {:.3}..{:.3} vs given {:.3}..{:.3}; sources {:?} vs {:?}",
        m_der / m_given,
        derived.views[v as usize].camera.depth_min,
        derived.views[v as usize].camera.depth_max,
        mvs.views[v as usize].camera.depth_min,
        mvs.views[v as usize].camera.depth_max,
        derived.sources_of(v).unwrap(),
        mvs.sources_of(v).unwrap()
    );
    assert!(m_der <= 1.25 * m_given + 0.002 * span);
    let _ = std::fs::remove_dir_all(&root);
}

fn write_json(root: &Path, text: &str) -> String {
    std::fs::write(root.join("transforms.json"), text).unwrap();
    let e = Scene::open(root).unwrap_err().to_string();
    println!("{e}");
    e
}

/// Bad transforms.json files: each error names the file and what to change.
#[test]
fn bad_transforms_files_name_the_file_and_the_frame() {
    let root = dir("bad");
    std::fs::create_dir_all(root.join("img")).unwrap();
    image::RgbImage::new(16, 8).save(root.join("img/a.png")).unwrap();
    let frame = r#"{"file_path": "img/a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#;
    let e = write_json(&root, "{\"frames\": [");
    assert!(e.contains("transforms.json") && e.contains("not valid JSON"), "{e}");
    let e = write_json(&root, &format!(r#"{{"camera_angle_x": 0.8, "k1": 0.1, "frames": [{frame}]}}"#));
    assert!(e.contains("distortion k1") && e.contains("undistort"), "{e}");
    let e = write_json(&root, &format!(r#"{{"frames": [{frame}]}}"#));
    assert!(e.contains("frame 0") && e.contains("focal length"), "{e}");
    let e = write_json(&root, r#"{"fl_x": 10, "frames": [{"file_path": "img/b", "transform_matrix": []}]}"#);
    assert!(e.contains("frame 0") && e.contains("img/b"), "{e}");
    let e = write_json(&root, &format!(r#"{{"fl_x": 10, "w": 20, "frames": [{frame}]}}"#));
    assert!(e.contains("16x8") && e.contains("20x8"), "{e}");
    let e = write_json(&root, &format!(r#"{{"fl_x": 10, "frames": [{frame}]}}"#));
    assert!(e.contains("at least 2"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}
