//! The bundled PatchmatchNet weights: equal to the published checkpoint tensor for
//! tensor, bit for bit; reproducible with `ddlmvs convert`; the default of `infer`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::fixture;
use ddlmvs::io::checkpoint::{load_torch_checkpoint, normalise_state_dict};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::safetensors_io::parse_safetensors;
use ddlmvs::model::Weights;
use ddlmvs::model::weights::{BUNDLED_PATCHMATCHNET, BUNDLED_PATCHMATCHNET_NAME};

const CKPT: &str = "weights/patchmatchnet/params_000007.ckpt";

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs_bundled_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ddlmvs(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ddlmvs")).args(args).output().expect("run ddlmvs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!text.contains("panicked"), "ddlmvs panicked: {text}");
    (out.status.success(), text)
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

#[test]
fn bundled_weights_equal_the_checkpoint_bit_for_bit() {
    let bundled = Weights::bundled_patchmatchnet().unwrap();
    let (_, meta) = parse_safetensors(BUNDLED_PATCHMATCHNET, Path::new("bundled")).unwrap();
    println!(
        "bundled: {} bytes, {} tensors, metadata {meta:?}",
        BUNDLED_PATCHMATCHNET.len(),
        bundled.tensors.len()
    );
    assert_eq!(meta.get("source").map(String::as_str), Some("params_000007.ckpt"));
    let values: usize = bundled.tensors.values().map(|t| t.data.len()).sum();
    assert_eq!(
        (bundled.tensors.len(), values),
        (208, 223_848),
        "tensor and value counts of the bundled file"
    );
    let Some(ck) = fixture(CKPT) else { return };
    // the checkpoint as the reader gives it: `module.` stripped, num_batches_tracked (int64) dropped
    let reference = normalise_state_dict(load_torch_checkpoint(&ck).unwrap()).unwrap();
    assert_eq!(reference.len(), bundled.tensors.len(), "same number of tensors");
    let mut compared = 0usize;
    for (name, want) in reference.iter() {
        let got = bundled
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("`{name}` missing from the bundled weights"));
        assert_eq!(got.shape, want.shape, "shape of `{name}`");
        let differing = got.data.iter().zip(&want.data).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differing, 0, "`{name}`: {differing} values differ in their bits");
        compared += got.data.len();
    }
    println!(
        "{} tensors, {compared} values: all bit-identical to {}",
        reference.len(),
        ck.display()
    );
    // what library users and the CLI get without a path
    let default = Weights::load_or_bundled(None).unwrap();
    assert_eq!(default.tensors, bundled.tensors);
    assert_eq!(Weights::source_name(None), BUNDLED_PATCHMATCHNET_NAME);
}

/// `ddlmvs convert` on the checkpoint gives the bundled file again: the same tensors in
/// the same order, bit for bit, and the same metadata. (Not always the same bytes: the
/// safetensors crate writes the metadata entries from a hash map, in any order.)
#[test]
fn converting_the_checkpoint_again_gives_the_bundled_file() {
    let Some(ck) = fixture(CKPT) else { return };
    let dir = tmp_dir("convert");
    let out = dir.join("params_000007.safetensors");
    let (ok, text) = ddlmvs(&["convert", &s(&ck), &s(&out)]);
    println!("{}", text.trim());
    assert!(ok, "convert failed: {text}");
    let bytes = std::fs::read(&out).unwrap();
    let (again, meta_again) = parse_safetensors(&bytes, &out).unwrap();
    let (bundled, meta) = parse_safetensors(BUNDLED_PATCHMATCHNET, Path::new("bundled")).unwrap();
    assert_eq!(bytes.len(), BUNDLED_PATCHMATCHNET.len(), "file size");
    assert_eq!(meta_again, meta, "metadata");
    let bits = |sd: &ddlmvs::io::checkpoint::StateDict| -> Vec<(String, Vec<usize>, Vec<u32>)> {
        sd.iter()
            .map(|(n, t)| (n.to_string(), t.shape.clone(), t.data.iter().map(|v| v.to_bits()).collect()))
            .collect()
    };
    assert!(bits(&again) == bits(&bundled), "re-converted tensors differ from the bundled ones");
    let data_start = |b: &[u8]| 8 + u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    assert!(
        bytes[data_start(&bytes)..] == BUNDLED_PATCHMATCHNET[data_start(BUNDLED_PATCHMATCHNET)..],
        "tensor data bytes differ"
    );
    println!(
        "re-conversion: {} bytes, {} tensors, data bytes and metadata identical to the bundled file",
        bytes.len(),
        again.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn help_names_the_default_weights() {
    for cmd in ["infer", "run", "train"] {
        let (ok, text) = ddlmvs(&[cmd, "--help"]);
        assert!(ok, "{cmd} --help failed");
        let line: String = text.split("--weights").nth(1).unwrap_or("").chars().take(260).collect();
        println!("{cmd} --weights{}", line.split_whitespace().collect::<Vec<_>>().join(" "));
        assert!(
            line.contains("bundled PatchmatchNet weights"),
            "{cmd} --help must say what the default is: {line}"
        );
    }
}

/// A 3-view 128x96 synthetic scene (with ground truth) in `dir/scene`.
fn synth_scene(dir: &Path) -> PathBuf {
    let scene = dir.join("scene");
    let (ok, text) = ddlmvs(&["synth", &s(&scene), "--seed", "5", "--views", "3", "--size", "128x96"]);
    assert!(ok, "synth failed: {text}");
    scene
}

#[test]
fn infer_runs_without_weights() {
    let dir = tmp_dir("infer");
    let scene = synth_scene(&dir);
    let out = dir.join("out");
    let t0 = std::time::Instant::now();
    let (ok, text) = ddlmvs(&["infer", &s(&scene), "--out", &s(&out), "--views", "0"]);
    println!(
        "infer without --weights ({:.1} s): {}",
        t0.elapsed().as_secs_f64(),
        text.lines()
            .filter(|l| l.contains("weights") || l.contains("views in"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    assert!(ok, "infer without --weights failed: {text}");
    assert!(
        text.contains(BUNDLED_PATCHMATCHNET_NAME),
        "infer should say it uses the bundled weights: {text}"
    );
    let (w, h, depth) = read_pfm(&out.join("depth_est/00000000.pfm")).unwrap();
    assert_eq!((w, h), (128, 96));
    let cam = ddlmvs::io::camera::read_cam_file(&scene.join("cams/00000000_cam.txt")).unwrap();
    let inside = depth
        .iter()
        .filter(|d| d.is_finite() && **d >= cam.depth_min && **d <= cam.depth_max)
        .count();
    let share = inside as f64 / depth.len() as f64;
    println!("{:.1} % of the depths lie in [{}, {}]", 100.0 * share, cam.depth_min, cam.depth_max);
    assert!(share > 0.99, "depth map should lie in the scene's depth range");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `train` without `--weights` trains on the bundled backbone and records it.
#[test]
fn train_runs_without_weights() {
    let dir = tmp_dir("train");
    let scene = synth_scene(&dir);
    let out = dir.join("run");
    let t0 = std::time::Instant::now();
    let args = [
        "train",
        &s(&scene),
        "--out",
        &s(&out),
        "--steps",
        "2",
        "--batch",
        "1",
        "--crop",
        "32x48",
        "--src-views",
        "2",
        "--checkpoint-every",
        "2",
    ];
    let (ok, text) = ddlmvs(&args);
    println!(
        "train without --weights ({:.1} s): {}",
        t0.elapsed().as_secs_f64(),
        text.lines().filter(|l| l.contains("wrote")).collect::<Vec<_>>().join(" | ")
    );
    assert!(ok, "train without --weights failed: {text}");
    let (sd, meta) = ddlmvs::io::safetensors_io::load_safetensors_with_metadata(&out.join("ddlmvs.safetensors")).unwrap();
    let config = meta.get("config").cloned().unwrap_or_default();
    println!("run record: {config}");
    assert!(
        config.contains(BUNDLED_PATCHMATCHNET_NAME),
        "the run should record the bundled backbone: {config}"
    );
    // the backbone in the trained file is the bundled one, unchanged
    let bundled = Weights::bundled_patchmatchnet().unwrap();
    let w = sd.get("feature.conv0.conv.weight").expect("backbone tensor in the trained file");
    assert_eq!(w.data, bundled.tensors["feature.conv0.conv.weight"].data);
    let _ = std::fs::remove_dir_all(&dir);
}
