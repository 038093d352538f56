//! The whole DDL-MVS model (PatchMatch backbone with DDL-MVS's control flow +
//! the mixture head) from its training checkpoint, against the reference run
//! on the temple scene in millimetres; head selection and its errors; the CLI
//! outputs of the DDL head.

mod common;
use common::{ddl_check, fixture, gpu};
use ddlmvs::cli::infer::run_plan;
use ddlmvs::engine::{Engine, EngineConfig, ImageInput, PreparedImage};
use ddlmvs::io::exr_io::read_exr_channels;
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::safetensors_io::{load_safetensors, load_weights};
use ddlmvs::io::scene::Scene;
use ddlmvs::model::HeadKind;
use ddlmvs::model::Weights;
use ddlmvs::model::ddl_head::DDL_MARKER;

const VIEWS: [u32; 5] = [0, 9, 1, 8, 13];

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn whole_model_matches_reference_seed23() {
    let (Some(ck), Some(rp), Some(scene_dir)) = (
        fixture("reference/ddl/ddlmvs_seed23.ckpt"),
        fixture("reference/ddl/ddlmvs_seed23.temple_view00.safetensors"),
        fixture("data/temple"),
    ) else {
        return;
    };
    let weights = Weights::load(&ck).unwrap();
    let engine = Engine::with_gpu(gpu(), &weights, EngineConfig::default()).unwrap();
    assert_eq!(engine.head(), HeadKind::Ddl, "head picked from the tensor names");
    assert!(
        !engine.config.network.propagate_stage3_first,
        "DDL-MVS control flow: no propagation at stage 3 iteration 1"
    );
    let scene = Scene::open(&scene_dir).unwrap();
    let scale = 1000.0f32; // metadata depth_scale: world units x 1000
    let prepared: Vec<PreparedImage> = VIEWS
        .iter()
        .map(|&id| {
            let (image, mut camera) = scene.load_network_image(id, None).unwrap();
            for r in 0..3 {
                camera.extrinsic[r][3] *= scale;
            }
            camera.depth_min *= scale;
            camera.depth_max *= scale;
            engine.prepare(&ImageInput { image, camera }).unwrap()
        })
        .collect();
    let cam = prepared[0].view.camera;
    let range = cam.depth_max - cam.depth_min;
    let srcs: Vec<&PreparedImage> = prepared[1..].iter().collect();
    let t = std::time::Instant::now();
    let res = engine.infer_view(&prepared[0], &srcs, true).unwrap();
    println!(
        "whole DDL-MVS model, 640x480, 4 sources: {:.2} s on {}",
        t.elapsed().as_secs_f64(),
        engine.gpu.adapter_name
    );
    let r = load_safetensors(&rp).unwrap();
    let mix = res.mixture.as_ref().expect("the DDL head returns its mixture");
    let mut got: Vec<(&str, &[f32])> = Vec::new();
    for (k, t) in &res.tensors {
        if k.ends_with(".depth") {
            got.push((k.as_str(), &t.data));
        }
    }
    assert_eq!(got.len(), 5, "PatchMatch iteration depths");
    got.push(("depth", &res.depth.data));
    got.push(("confidence", &res.confidence.data));
    for (k, t) in mix.named() {
        got.push((k, &t.data));
    }
    // Confidence is held to a lower share, as in PatchmatchNet's 640x480 parity
    // test (tests/parity_patchmatchnet.rs): it is a sum over the most peaked
    // stage-1 probabilities, where float round-off in the PatchMatch convolutions
    // (summed in another order than oneDNN's) moves a few percent of pixels by
    // more than 1e-3 although every depth agrees; the share within 1e-2 is printed.
    let relaxed = [("confidence", 0.96)];
    let fails = ddl_check(
        "model",
        &got,
        &|k| r.get(k).unwrap_or_else(|| panic!("reference lacks {k}")).data.clone(),
        range,
        false,
        &relaxed,
    );
    assert!(fails.is_empty(), "out of tolerance: {fails:?}");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn head_selection_and_missing_head_weights() {
    let (Some(pm), Some(ddl)) = (
        fixture("weights/patchmatchnet/params_000007.ckpt"),
        fixture("reference/ddl/ddlmvs_seed23.ckpt"),
    ) else {
        return;
    };
    let pm_w = Weights::load(&pm).unwrap();
    let ddl_w = Weights::load(&ddl).unwrap();
    assert_eq!(HeadKind::detect(&pm_w), HeadKind::PatchmatchNet);
    assert_eq!(HeadKind::detect(&ddl_w), HeadKind::Ddl);
    // The checkpoint's safetensors conversion (`ddlmvs convert`) is detected the same way.
    let st = std::env::temp_dir().join(format!("ddlmvs_seed23_{}.safetensors", std::process::id()));
    ddlmvs::cli::convert::run(&ddlmvs::cli::convert::ConvertArgs {
        input: ddl.clone(),
        output: st.clone(),
        weights: None,
    })
    .unwrap();
    let conv_w = Weights::load(&st).unwrap();
    std::fs::remove_file(&st).unwrap();
    assert_eq!(HeadKind::detect(&conv_w), HeadKind::Ddl);
    assert_eq!(conv_w.tensors.len(), ddl_w.tensors.len());
    println!(
        "DDL-MVS checkpoint: {} tensors after stripping module. (safetensors conversion: {})",
        ddl_w.tensors.len(),
        conv_w.tensors.len()
    );
    // --head ddl on PatchmatchNet weights: an error naming the head's tensor.
    let cfg = EngineConfig {
        head: Some(HeadKind::Ddl),
        ..EngineConfig::default()
    };
    let e = Engine::with_gpu(gpu(), &pm_w, cfg)
        .err()
        .expect("PatchmatchNet weights have no DDL head")
        .to_string();
    println!("--head ddl with PatchmatchNet weights: {e}");
    assert!(e.contains(DDL_MARKER), "{e}");
    // --head patchmatchnet on DDL-MVS weights works (conv3 / res are in its state dict).
    let cfg = EngineConfig {
        head: Some(HeadKind::PatchmatchNet),
        ..EngineConfig::default()
    };
    let eng = Engine::with_gpu(gpu(), &ddl_w, cfg).unwrap();
    assert_eq!(eng.head(), HeadKind::PatchmatchNet);
    assert!(eng.config.network.propagate_stage3_first);
    // ... and fails naming the tensor when conv3 is missing.
    let mut w = ddl_w.clone();
    w.tensors.remove("upsample_net.conv3.conv.weight");
    let e = Engine::with_gpu(gpu(), &w, cfg).err().expect("conv3 missing").to_string();
    println!("--head patchmatchnet without conv3: {e}");
    assert!(e.contains("upsample_net.conv3.conv.weight"), "{e}");
    // A DDL checkpoint with a missing or mis-shaped head tensor (auto-detected head).
    for name in ["upsample_net.mlpconv3.bn.running_mean", "upsample_net.mlpdeconv6.weight"] {
        let refusal = |edit: &dyn Fn(&mut Weights), what: &str| {
            let mut w = ddl_w.clone();
            edit(&mut w);
            let e = Engine::with_gpu(gpu(), &w, EngineConfig::default()).err().expect(what).to_string();
            println!("DDL checkpoint with {what} {name}: {e}");
            e
        };
        let e = refusal(&|w| drop(w.tensors.remove(name)), "missing");
        assert!(e.contains(name) && e.contains("missing"), "{e}");
        let e = refusal(&|w| w.tensors.get_mut(name).unwrap().shape.insert(0, 1), "mis-shaped");
        assert!(e.contains(name) && e.contains("shape"), "{e}");
    }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn infer_writes_ddl_outputs() {
    let (Some(ck), Some(scene_dir)) = (fixture("reference/ddl/ddlmvs_seed23.ckpt"), fixture("data/temple")) else {
        return;
    };
    let weights = load_weights(&ck).unwrap();
    let weights = ddlmvs::model::Weights::from_pairs(weights.into_vec());
    let engine = Engine::with_gpu(gpu(), &weights, EngineConfig::default()).unwrap();
    let scene = Scene::open(&scene_dir).unwrap();
    let out = std::env::temp_dir().join(format!("ddlmvs_ddl_outputs_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let plan = vec![(0u32, vec![9u32, 1])];
    run_plan(&engine, &scene, &plan, Some(160), &out, true).unwrap();
    let (w, h, edge) = read_pfm(&out.join("edge/00000000.pfm")).unwrap();
    assert_eq!((w, h), (160, 120));
    assert!(edge.iter().all(|v| (0.0..=1.0).contains(v)));
    let ((ew, eh), chans) = read_exr_channels(&out.join("mixture/00000000.exr")).unwrap();
    let mut names: Vec<&str> = chans.iter().map(|(n, _)| n.as_str()).collect();
    names.sort();
    println!("mixture EXR {ew}x{eh}: channels {names:?}");
    assert_eq!((ew, eh), (160, 120));
    assert_eq!(names, ["edge", "mode", "mu0", "mu1", "pi0", "sigma0", "sigma1"]);
    let exr_edge = &chans.iter().find(|(n, _)| n == "edge").unwrap().1;
    assert_eq!(exr_edge, &edge, "EXR edge = PFM edge");
    for p in [
        "preview/00000000_edge.png",
        "preview/00000000_pi0.png",
        "preview/00000000_depth.png",
    ] {
        assert!(out.join(p).is_file(), "{p} missing");
    }
    let dump = load_safetensors(&out.join("tensors/00000000.safetensors")).unwrap();
    for k in [
        "edge",
        "pi0",
        "mu0",
        "mu1",
        "sigma0",
        "sigma1",
        "mode_mask",
        "depth",
        "confidence",
        "patchmatch1.iter0.depth",
    ] {
        assert!(dump.contains(k), "dump lacks {k}");
    }
    std::fs::remove_dir_all(&out).unwrap();
}
