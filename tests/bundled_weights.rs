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
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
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
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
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
    // Metadata entries are written in key order, so the whole file is reproducible.
    assert!(bytes == BUNDLED_PATCHMATCHNET, "re-converted file differs from the bundled one");
    println!(
        "re-conversion: {} bytes, {} tensors, identical to the bundled file byte for byte",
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

/// A fresh scratch folder for `tag` and a 3-view 128x96 synthetic scene (with ground
/// truth) in its `scene`.
fn synth_scene(tag: &str) -> (PathBuf, PathBuf) {
    let dir = tmp_dir(tag);
    let scene = dir.join("scene");
    let (ok, text) = ddlmvs(&["synth", &s(&scene), "--seed", "5", "--views", "3", "--size", "128x96"]);
    assert!(ok, "synth failed: {text}");
    (dir, scene)
}

#[test]
fn infer_runs_without_weights() {
    let (dir, scene) = synth_scene("infer");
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
    let (dir, scene) = synth_scene("train");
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
        "32x64",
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

/// The bundled DDL-MVS model: every tensor of PatchmatchNet's network (the backbone,
/// fine-tuned end to end with `train --full`: same names and shapes, finite) plus a
/// complete DDL head (every tensor the training writes), picked as the DDL head by the
/// names; its metadata names how it was trained.
#[test]
fn bundled_ddl_weights_are_the_backbone_plus_a_trained_head() {
    use ddlmvs::model::HeadKind;
    use ddlmvs::train::init::head_tensors;
    let ddl = Weights::bundled_ddl().unwrap();
    let pm = Weights::bundled_patchmatchnet().unwrap();
    assert_eq!(HeadKind::detect(&ddl), HeadKind::Ddl);
    let (mut backbone, mut moved) = (0, 0);
    for (k, t) in &pm.tensors {
        if k.starts_with("upsample_net.") {
            continue;
        }
        let d = ddl
            .tensors
            .get(k)
            .unwrap_or_else(|| panic!("{k} missing from the bundled DDL model"));
        assert_eq!(d.shape, t.shape, "{k}: shape differs from PatchmatchNet's");
        assert!(d.data.iter().all(|v| v.is_finite()), "{k} has a non-finite value");
        moved += usize::from(d.data != t.data);
        backbone += 1;
    }
    let head = head_tensors();
    for (name, shape, _) in &head {
        let t = ddl.tensors.get(name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!(&t.shape, shape, "{name}");
        assert!(t.data.iter().all(|v| v.is_finite()), "{name} has a non-finite value");
    }
    println!(
        "bundled DDL model: {} tensors = {backbone} backbone ({moved} fine-tuned away from PatchmatchNet's) + {} head",
        ddl.tensors.len(),
        head.len()
    );
    assert_eq!(ddl.tensors.len(), backbone + head.len(), "no stray tensors");
    assert!(moved > 0, "an end-to-end model's backbone differs from PatchmatchNet's");
    let meta = parse_safetensors(ddlmvs::model::weights::BUNDLED_DDL, Path::new("bundled"))
        .unwrap()
        .1;
    let source = meta.get("source").cloned().unwrap_or_default();
    assert!(source.contains("train --full"), "metadata source: {source}");
}

/// `ddlmvs convert` turns a training checkpoint into a model file: the backbone, then
/// the checkpoint's head tensors bit for bit, without the Adam moments.
#[test]
fn convert_exports_a_training_checkpoint_as_a_model() {
    use ddlmvs::model::HeadKind;
    use ddlmvs::train::state::{TrainState, save_checkpoint};
    let dir = tmp_dir("export");
    let ckpt = dir.join("ckpt_00000000.safetensors");
    let state = TrainState::fresh(7, "{\"test\":true}");
    save_checkpoint(&ckpt, &state).unwrap();
    let out = dir.join("model.safetensors");
    let (ok, text) = ddlmvs(&["convert", &s(&ckpt), &s(&out)]);
    println!("{text}");
    assert!(ok, "{text}");
    let m = Weights::load(&out).unwrap();
    assert_eq!(HeadKind::detect(&m), HeadKind::Ddl);
    for (name, t) in state.params.iter() {
        assert_eq!(m.tensors.get(name).map(|x| &x.data), Some(&t.data), "{name}");
    }
    assert!(m.tensors.keys().all(|k| !k.starts_with("adam.")), "moments must not be exported");
    assert!(m.tensors.contains_key("feature.conv0.conv.weight") || m.tensors.keys().any(|k| k.starts_with("feature.")));
    // A damaged checkpoint is refused with its name.
    let bad = dir.join("ckpt_00000001.safetensors");
    let bytes = std::fs::read(&ckpt).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let (ok, text) = ddlmvs(&["convert", &s(&bad), &s(&dir.join("x.safetensors"))]);
    println!("{text}");
    assert!(!ok && text.contains("ckpt_00000001"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}
