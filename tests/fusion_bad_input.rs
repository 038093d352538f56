//! Bad input to `fuse` (files on disk): clear errors naming the file, never a panic;
//! the documented accepted variants (max-dim-sized depth maps, --nonfinite-as-invalid).

mod common;
mod fusion_support;

use std::path::{Path, PathBuf};
use std::process::Command;

use ddlmvs::cli::fuse::fuse_scene;
use ddlmvs::fusion::{Fuser, FusionParams};
use ddlmvs::io::pfm::{read_pfm, write_pfm};
use ddlmvs::io::scene::Scene;

const PARAMS: FusionParams = FusionParams {
    photo: 0.3,
    geo_views: 1,
    geo_pixel: 1.0,
    geo_depth: 0.01,
};

fn scene_dir(tag: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("ddlmvs_fusion_bad_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let views = fusion_support::views(5, &[(32, 24); 3], 0.005);
    fusion_support::write_scene(&root, &views);
    root
}

fn fuse_err(root: &Path) -> String {
    let scene = Scene::open(root).unwrap();
    let fuser = Fuser::cpu(PARAMS).unwrap();
    let e = fuse_scene(&fuser, &scene, &root.join("out"), None, false, false)
        .unwrap_err()
        .to_string();
    println!("error: {e}");
    e
}

#[test]
fn good_scene_fuses() {
    let root = scene_dir("good");
    let scene = Scene::open(&root).unwrap();
    let fuser = Fuser::new(common::gpu(), PARAMS).unwrap();
    let (cloud, s) = fuse_scene(&fuser, &scene, &root.join("out"), Some(&root.join("mask")), false, false).unwrap();
    println!("{s}");
    assert!(cloud.len() > 500 && s.views == 3);
    assert!(root.join("mask/00000002_final.png").is_file());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn missing_depth_map_names_the_file() {
    let root = scene_dir("missing");
    std::fs::remove_file(root.join("out/depth_est/00000002.pfm")).unwrap();
    let e = fuse_err(&root);
    assert!(e.contains("depth_est/00000002.pfm") && e.contains("missing"), "{e}");
    std::fs::remove_file(root.join("out/confidence/00000000.pfm")).unwrap();
    let e = fuse_err(&root);
    assert!(e.contains("confidence/00000000.pfm"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn wrong_size_depth_map_names_the_file() {
    let root = scene_dir("size");
    let p = root.join("out/depth_est/00000001.pfm");
    write_pfm(&p, 30, 24, &vec![1.0; 30 * 24]).unwrap();
    let e = fuse_err(&root);
    assert!(
        e.contains("depth_est/00000001.pfm") && e.contains("30x24") && e.contains("32x24"),
        "{e}"
    );
    // confidence of another size than its depth map
    let root2 = scene_dir("confsize");
    write_pfm(&root2.join("out/confidence/00000000.pfm"), 16, 12, &vec![1.0; 16 * 12]).unwrap();
    let e = fuse_err(&root2);
    assert!(e.contains("confidence/00000000.pfm") && e.contains("16x12"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&root2);
}

#[test]
fn depth_maps_at_max_dim_size_are_accepted() {
    // 32x24 images, 16x12 depth maps: what `infer --max-dim 16` gives; K is scaled by 1/2.
    let root = scene_dir("maxdim");
    for i in 0..3 {
        for sub in ["depth_est", "confidence"] {
            let p = root.join(format!("out/{sub}/{i:08}.pfm"));
            let (w, _, d) = read_pfm(&p).unwrap();
            let half: Vec<f32> = (0..12)
                .flat_map(|y| (0..16).map(move |x| (y, x)))
                .map(|(y, x)| d[2 * y * w + 2 * x])
                .collect();
            write_pfm(&p, 16, 12, &half).unwrap();
        }
    }
    let scene = Scene::open(&root).unwrap();
    let fuser = Fuser::cpu(PARAMS).unwrap();
    let (cloud, s) = fuse_scene(&fuser, &scene, &root.join("out"), None, false, false).unwrap();
    println!("half-size depth maps: {s}");
    assert!(cloud.len() > 100);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn nan_depths_are_refused_or_reported() {
    let root = scene_dir("nan");
    let p = root.join("out/depth_est/00000001.pfm");
    let (w, h, mut d) = read_pfm(&p).unwrap();
    d[3 * w + 4] = f32::NAN;
    d[10] = f32::NEG_INFINITY;
    write_pfm(&p, w, h, &d).unwrap();
    let e = fuse_err(&root);
    assert!(
        e.contains("depth_est/00000001.pfm") && e.contains("2 non-finite") && e.contains("column 10, row 0"),
        "{e}"
    );
    // accepted as invalid pixels when asked, and reported
    let scene = Scene::open(&root).unwrap();
    let fuser = Fuser::new(common::gpu(), PARAMS).unwrap();
    let masks = root.join("mask");
    let (_, s) = fuse_scene(&fuser, &scene, &root.join("out"), Some(&masks), true, false).unwrap();
    println!("with nonfinite_as_invalid: {s}");
    assert_eq!(s.nonfinite_values, 2);
    let m = image::open(masks.join("00000001_final.png")).unwrap().to_luma8();
    assert_eq!((m.get_pixel(4, 3).0[0], m.get_pixel(10, 0).0[0]), (0, 0));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn cli_fuse_writes_ply_and_masks_or_fails_cleanly() {
    let root = scene_dir("cli");
    let exe = env!("CARGO_BIN_EXE_ddlmvs");
    let ply = root.join("res/cloud.ply");
    std::fs::create_dir_all(root.join("res")).unwrap();
    let args = |extra: &[&str]| {
        let mut c = Command::new(exe);
        c.arg("fuse")
            .arg(&root)
            .arg("--depths")
            .arg(root.join("out"))
            .arg("--out")
            .arg(&ply)
            .args(["--geo-views", "1", "--photo", "0.3"])
            .args(extra);
        c.output().unwrap()
    };
    let o = args(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    println!("{err}");
    assert!(o.status.success(), "{err}");
    assert!(err.contains("points from 3 views"));
    let cloud = ddlmvs::fusion::ply::read_ply(&ply).unwrap();
    assert!(cloud.len() > 500);
    assert!(root.join("res/mask/00000000_final.png").is_file());
    std::fs::remove_file(root.join("out/depth_est/00000001.pfm")).unwrap();
    let o = args(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    println!("{err}");
    assert_eq!(o.status.code(), Some(1));
    assert!(err.contains("depth_est/00000001.pfm") && !err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// `fuse` says where each view's pixels went: every pixel counted once, the kept count
/// equal to the mask's, and a warning naming the threshold to change when a view keeps
/// under 5 % of its pixels (here forced by an unreachable --photo, then --geo-views).
#[test]
fn filter_report_counts_every_pixel_and_names_the_threshold() {
    let root = scene_dir("report");
    let scene = Scene::open(&root).unwrap();
    let fuse = |p: FusionParams| {
        let fuser = Fuser::cpu(p).unwrap();
        let (cloud, s) = fuse_scene(&fuser, &scene, &root.join("out"), None, false, false).unwrap();
        let report = s.filter_report(&p);
        println!("{report}");
        (cloud, s, report)
    };
    let (cloud, s, report) = fuse(PARAMS);
    assert_eq!(s.per_view.len(), 3);
    for (_, st) in &s.per_view {
        assert_eq!(st.no_depth + st.low_confidence + st.inconsistent + st.kept, st.pixels, "{st:?}");
    }
    assert_eq!(s.per_view.iter().map(|(_, st)| st.kept).sum::<usize>(), cloud.len());
    assert!(!report.contains("warning"), "a well-fused scene warns: {report}");
    let (_, _, report) = fuse(FusionParams { photo: 2.0, ..PARAMS });
    assert_eq!(report.matches("warning").count(), 3, "{report}");
    assert!(report.contains("--photo (now 2)"), "{report}");
    let (_, _, report) = fuse(FusionParams { geo_views: 9, ..PARAMS });
    assert!(report.contains("--geo-views (now 9)"), "{report}");
    let _ = std::fs::remove_dir_all(&root);
}
