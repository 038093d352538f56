//! Bad input is normal input: every case exits non-zero with a message that
//! names the file (and line) and what is wrong, and never panics. Outputs
//! written before a failure stay whole.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::fixture;

fn ddlmvs(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ddlmvs")).args(args).output().expect("run ddlmvs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!stderr.contains("panicked"), "ddlmvs panicked: {stderr}");
    (out.status.success(), stderr)
}

/// A 3-view copy of the temple scene in a fresh temp folder; views 0 and 1
/// are references, each with the other two views as sources.
fn small_scene(name: &str) -> Option<PathBuf> {
    let temple = fixture("data/temple")?;
    let dir = std::env::temp_dir().join(format!("ddlmvs-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("cams")).unwrap();
    for id in [0, 1, 9] {
        let f = format!("{id:08}");
        std::fs::copy(temple.join(format!("images/{f}.png")), dir.join(format!("images/{f}.png"))).unwrap();
        std::fs::copy(temple.join(format!("cams/{f}_cam.txt")), dir.join(format!("cams/{f}_cam.txt"))).unwrap();
    }
    std::fs::write(dir.join("pair.txt"), "2\n0\n2 9 1.0 1 0.5\n1\n2 0 1.0 9 0.5\n").unwrap();
    Some(dir)
}

fn weights() -> Option<PathBuf> {
    fixture("weights/patchmatchnet/params_000007.ckpt")
}

fn expect_error(args: &[&str], must_contain: &[&str]) {
    let (ok, stderr) = ddlmvs(args);
    println!(
        "ddlmvs {}\n  -> {}",
        args.join(" "),
        stderr
            .lines()
            .filter(|l| !l.contains("XDG_RUNTIME_DIR"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    assert!(!ok, "expected a non-zero exit");
    for s in must_contain {
        assert!(stderr.contains(s), "stderr should mention `{s}`: {stderr}");
    }
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn missing_scene_and_weights_are_named() {
    let Some(w) = weights() else { return };
    expect_error(
        &["infer", "/nonexistent/scene", "--weights", &s(&w), "--out", "/tmp/x"],
        &["/nonexistent/scene"],
    );
    let Some(scene) = small_scene("noweights") else { return };
    expect_error(
        &["infer", &s(&scene), "--weights", "/nonexistent.ckpt", "--out", "/tmp/x"],
        &["/nonexistent.ckpt"],
    );
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn malformed_cam_files_name_file_and_line() {
    let (Some(w), Some(scene)) = (weights(), small_scene("badcam")) else {
        return;
    };
    let cam = scene.join("cams/00000001_cam.txt");
    let good = std::fs::read_to_string(&cam).unwrap();
    let out = scene.join("out");
    // Replaces token `tok` of 1-based line `line`.
    let edit = |line: usize, tok: usize, new: &str| -> String {
        let mut lines: Vec<String> = good.lines().map(str::to_string).collect();
        let mut toks: Vec<String> = lines[line - 1].split_whitespace().map(str::to_string).collect();
        toks[tok] = new.to_string();
        lines[line - 1] = toks.join(" ");
        lines.join("\n")
    };
    let cases: [(String, &[&str]); 5] = [
        (edit(3, 1, "abc"), &["00000001_cam.txt:3"]),
        (good.lines().take(6).collect::<Vec<_>>().join("\n"), &["00000001_cam.txt"]),
        (edit(8, 0, "NaN"), &["00000001_cam.txt:8"]),
        (edit(12, 0, "0.9"), &["00000001_cam.txt:12"]),
        (edit(8, 0, "0").replace("1525.9", "0"), &["00000001_cam.txt"]),
    ];
    for (text, needles) in cases {
        std::fs::write(&cam, text).unwrap();
        expect_error(&["infer", &s(&scene), "--weights", &s(&w), "--out", &s(&out)], needles);
    }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn corrupt_and_foreign_checkpoints_are_refused() {
    let (Some(w), Some(scene)) = (weights(), small_scene("badckpt")) else {
        return;
    };
    let bytes = std::fs::read(&w).unwrap();
    let trunc = scene.join("truncated.ckpt");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&trunc), "--out", &s(&scene.join("o"))],
        &["truncated.ckpt"],
    );
    let foreign = scene.join("images/00000000.png");
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&foreign), "--out", &s(&scene.join("o"))],
        &["00000000.png"],
    );
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn bad_view_selection_and_image_sizes_are_reported() {
    let (Some(w), Some(scene)) = (weights(), small_scene("badviews")) else {
        return;
    };
    let out = s(&scene.join("o"));
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&w), "--out", &out, "--views", "7"],
        &["view 7"],
    );
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&w), "--out", &out, "--views", "x-2"],
        &["--views"],
    );
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&w), "--out", &out, "--src-views", "0"],
        &["--src-views"],
    );
    // a source image of another size
    let img = image::RgbImage::from_pixel(320, 240, image::Rgb([100, 120, 140]));
    img.save(scene.join("images/00000009.png")).unwrap();
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&w), "--out", &out, "--views", "0"],
        &["size"],
    );
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn outputs_written_before_a_failure_stay_whole() {
    let (Some(w), Some(scene)) = (weights(), small_scene("partial")) else {
        return;
    };
    // View 1 is the second reference; its image is corrupt, so the run fails
    // there, after view 0's maps were written.
    std::fs::write(scene.join("images/00000001.png"), b"\x89PNG\r\n\x1a\n not really").unwrap();
    std::fs::write(scene.join("pair.txt"), "2\n0\n1 9 1.0\n1\n1 0 1.0\n").unwrap();
    let out = scene.join("out");
    expect_error(
        &["infer", &s(&scene), "--weights", &s(&w), "--out", &s(&out), "--max-dim", "160"],
        &["00000001.png"],
    );
    let (w0, h0, d) = ddlmvs::io::pfm::read_pfm(&out.join("depth_est/00000000.pfm")).unwrap();
    let finite = d.iter().filter(|v| v.is_finite() && **v > 0.0).count();
    println!("view 0 depth map survived the failure: {w0}x{h0}, {finite} finite positive depths");
    assert_eq!((w0, h0), (160, 120));
    assert_eq!(finite, w0 * h0);
    let leftovers: Vec<_> = std::fs::read_dir(out.join("depth_est"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left behind");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn misshaped_weight_tensor_is_named() {
    let Some(w) = weights() else { return };
    let mut weights = ddlmvs::model::Weights::load(&w).unwrap();
    let t = weights.tensors.get_mut("patchmatch_2.eval_conv.weight").unwrap();
    t.shape = vec![18, 16, 3, 6];
    let err = ddlmvs::model::PatchmatchNet::load(&weights, &common::gpu())
        .err()
        .expect("must fail");
    println!("mis-shaped tensor: {err}");
    assert!(err.to_string().contains("patchmatch_2.eval_conv.weight") && err.to_string().contains("shape"));
    weights.tensors.remove("feature.conv3.bn.running_var");
    let err = ddlmvs::model::PatchmatchNet::load(&weights, &common::gpu())
        .err()
        .expect("must fail");
    println!("missing tensor: {err}");
    assert!(err.to_string().contains("feature.conv3.bn.running_var"));
}

#[test]
fn tune_refuses_a_bad_size_and_head() {
    expect_error(&["tune", "--size", "640by480"], &["--size", "640by480"]);
    expect_error(&["tune", "--size", "0x480"], &["--size"]);
    expect_error(&["tune", "--head", "mvsnet"], &["mvsnet"]);
}

#[test]
fn precompile_and_train_refuse_bad_shapes_and_shares() {
    expect_error(&["precompile", "--train", "2x30x64"], &["--train 2x30x64", "multiples of 8"]);
    expect_error(&["precompile", "--train", "0x32x64"], &["--train 0x32x64"]);
    expect_error(
        &["train", "--real", "nowhere", "--out", "/tmp/ddlmvs-never", "--real-share", "1.5"],
        &["--real-share 1.5", "[0, 1]"],
    );
}

/// `DDLMVS_DUMP_WGSL=DIR` writes every kernel a run builds, as the driver gets it:
/// constants first, `//#if` blocks resolved.
#[test]
fn dump_wgsl_writes_every_assembled_kernel() {
    let dir = std::env::temp_dir().join(format!("ddlmvs-dump-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
        .args(["precompile", "--size", "64x48", "--src-views", "1", "--train", "1x16x32"])
        .env("DDLMVS_DUMP_WGSL", &dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    let train: Vec<_> = files.iter().filter(|p| p.to_string_lossy().contains("conv2d_train")).collect();
    println!("{} kernels dumped, {} of them conv2d_train", files.len(), train.len());
    assert!(files.len() > 20 && !train.is_empty());
    for f in &files {
        let src = std::fs::read_to_string(f).unwrap();
        assert!(src.contains("fn main("), "{}: no entry point", f.display());
        let directive = src.lines().any(|l| l.trim_start().starts_with("//#"));
        assert!(!directive, "{}: a //#if directive was left in", f.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A view whose memory budget is too small for even its smallest windows is refused as
/// what it is, not as a compile failure: the message names the image, its size, the budget
/// and the option that raises it. (Views over the binding limit no longer fail: they run
/// in windows, tests/view_tiles.rs.)
#[test]
fn view_over_the_memory_budget_names_the_image_and_the_option() {
    let dir = std::env::temp_dir().join(format!("ddlmvs-cli-big-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (ok, log) = ddlmvs(&["synth", &s(&dir), "--views", "2", "--size", "320x240"]);
    assert!(ok, "{log}");
    let (scene, out) = (s(&dir), s(&dir.join("out")));
    let args = [
        "infer",
        &scene,
        "--views",
        "0",
        "--src-views",
        "1",
        "--head",
        "ddl",
        "--out",
        &out,
        "--max-gpu-memory",
        "8M",
    ];
    expect_error(&args, &["00000000.png", "320x240", "--max-gpu-memory", "budget of 8 MiB"]);
    let (_, log) = ddlmvs(&args);
    assert!(!log.contains("compiling"), "a memory limit is not a compile error: {log}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `fuse --max-normal-error` needs `--merge` and a finite angle >= 0.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn fuse_merge_refuses_a_bad_normal_angle() {
    let Some(dir) = small_scene("merge-angle") else { return };
    let (scene, ply) = (s(&dir), s(&dir.join("out.ply")));
    let base = ["fuse", scene.as_str(), "--depths", scene.as_str(), "--out", ply.as_str()];
    expect_error(&[&base[..], &["--max-normal-error", "10"]].concat(), &["--merge"]);
    expect_error(
        &[&base[..], &["--merge", "--max-normal-error=-5"]].concat(),
        &["--max-normal-error", "-5"],
    );
    assert!(!dir.join("out.ply").exists(), "nothing is written for a refused option");
    let _ = std::fs::remove_dir_all(&dir);
}
