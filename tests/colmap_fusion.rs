//! COLMAP's own fusion of our maps on a COLMAP-made workspace (issue 21, part 3): pycolmap
//! reconstructs the temple photos (SIFT, exhaustive matching, incremental mapping, then
//! undistortion), `ddlmvs infer --format colmap` writes depth and normal maps into a dense
//! workspace, and `pycolmap.stereo_fusion` with its default options fuses them beside
//! `ddlmvs fuse --merge` with matching thresholds. Skipped (and says so) where pycolmap is not
//! installed; `.ci/run` installs it.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::fixture;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-colmapfuse-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

fn ddlmvs(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_ddlmvs")).args(args).output().expect("run ddlmvs");
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success() && !log.contains("panicked"), "ddlmvs {args:?} failed: {log}");
    log
}

fn python(script: &str) -> String {
    let out = Command::new("python3").args(["-c", script]).output().expect("run python3");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "pycolmap failed: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The last integer on the last line `key` starts.
fn count_after(text: &str, key: &str) -> usize {
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with(key))
        .unwrap_or_else(|| panic!("no '{key}' in {text}"));
    line.split_whitespace().filter_map(|w| w.parse().ok()).next_back().unwrap()
}

/// Points of `pycolmap.stereo_fusion` on workspace `ws` with `max_normal_error` degrees.
fn colmap_points(ws: &Path, max_normal_error: f32) -> usize {
    let script = format!(
        "import pycolmap\no = pycolmap.StereoFusionOptions()\no.max_normal_error = {max_normal_error}\n\
         rec = pycolmap.stereo_fusion({:?}, {:?}, workspace_format='COLMAP', input_type='geometric', options=o, output_type='PLY')\n\
         print('points', rec.num_points3D())\n",
        s(&ws.join(format!("colmap_{max_normal_error}.ply"))),
        s(ws)
    );
    count_after(&python(&script), "points")
}

/// COLMAP's default fusion keeps at least half as many points as `ddlmvs fuse --merge` with
/// the same thresholds (5 pixels a point, 2 px, 1 %); and with its normal check off, COLMAP
/// and `--merge` count within 10 % of each other, so the two define a point the same way.
/// Measured at --max-dim 320 (2026-12-24, pycolmap 4.2.1): 11,216 against 17,946 (62.5 %);
/// normal check off 17,562. At full size (639×479): 49,624 against 67,009 (74 %), 65,473.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn colmap_keeps_half_of_our_merged_points_on_a_colmap_made_workspace() {
    let Some(temple) = fixture("data/temple") else { return };
    let probe = Command::new("python3").args(["-c", "import pycolmap"]).output();
    if !probe.map(|o| o.status.success()).unwrap_or(false) {
        println!("skipped: COLMAP's fusion of our maps (pycolmap is not installed; `pip install pycolmap`)");
        return;
    }
    let root = tmp("sfm");
    let sfm = format!(
        "import pycolmap, pathlib\nroot = pathlib.Path({:?}); img = pathlib.Path({:?})\n\
         pycolmap.extract_features(root / 'db.db', img, camera_mode=pycolmap.CameraMode.SINGLE)\n\
         pycolmap.match_exhaustive(root / 'db.db')\n(root / 'sparse').mkdir()\n\
         maps = pycolmap.incremental_mapping(root / 'db.db', img, root / 'sparse')\n\
         best = max(maps.values(), key=lambda r: r.num_reg_images())\nbest.write(root / 'sparse')\n\
         pycolmap.undistort_images(root / 'ws', root / 'sparse', img)\n\
         print('registered', best.num_reg_images())\n",
        s(&root),
        s(&temple.join("images"))
    );
    let registered = count_after(&python(&sfm), "registered");
    println!("pycolmap registered {registered} of the 16 temple photos");
    assert!(registered >= 8, "the reconstruction should register most photos");
    let dense = root.join("dense");
    ddlmvs(&[
        "infer",
        &s(&root.join("ws")),
        "--out",
        &s(&dense),
        "--format",
        "colmap",
        "--max-dim",
        "320",
    ]);
    let (ws, depths, ply) = (s(&root.join("ws")), s(&dense), s(&dense.join("merged.ply")));
    let log = ddlmvs(&[
        "fuse",
        &ws,
        "--depths",
        &depths,
        "--out",
        &ply,
        "--merge",
        "--geo-pixel",
        "2",
        "--geo-depth",
        "0.01",
        "--geo-views",
        "4",
    ]);
    let summary = log.lines().find(|l| l.contains(" points from ")).expect("fuse prints its summary");
    let ours: usize = summary.split_whitespace().next().and_then(|w| w.parse().ok()).unwrap();
    let colmap_default = colmap_points(&dense, 10.0);
    let colmap_no_normals = colmap_points(&dense, 180.0);
    let share = colmap_default as f64 / ours as f64;
    let same = (colmap_no_normals as f64 / ours as f64 - 1.0).abs();
    println!(
        "COLMAP default fusion {colmap_default} points, `ddlmvs fuse --merge` {ours}: {:.1} % (tolerance >= 50 %); \
         COLMAP with the normal check off {colmap_no_normals}, {:.1} % from ours (tolerance 10 %)",
        100.0 * share,
        100.0 * same
    );
    assert!(share >= 0.5, "COLMAP's normal check rejects too many of our pixels");
    assert!(same <= 0.1, "--merge should count points as COLMAP does");
    let _ = std::fs::remove_dir_all(&root);
}
