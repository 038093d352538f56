//! The bundled DDL-MVS model against PatchmatchNet on a real photograph with measured depth
//! (issue 18): Middlebury Wood2, held out from every training run, view 1 with its 4 best
//! sources, scored against the structured-light ground truth. Same views and sources; each
//! with its own weights (the DDL model's backbone was fine-tuned end to end with it). The
//! DDL model must have an MAE at most 0.9× PatchmatchNet's (measured 10.90 against 19.28 mm,
//! 0.57×) and the lower boundary MAE.

mod common;

use ddlmvs::cli::infer::run_plan;
use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::eval::{EvalOptions, evaluate_dirs};
use ddlmvs::io::scene::Scene;
use ddlmvs::model::{HeadKind, Weights};

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn bundled_ddl_beats_patchmatchnet_on_a_held_out_middlebury_scene() {
    let Some(dir) = common::fixture("data/middlebury/Wood2") else {
        return;
    };
    let scene = Scene::open(&dir).unwrap();
    let plan = vec![(1u32, scene.sources_of(1).unwrap()[..4].to_vec())];
    let root = common::fresh_dir("real-wood2");
    let mut scores = Vec::new();
    for (head, weights) in [
        (HeadKind::PatchmatchNet, Weights::bundled_patchmatchnet().unwrap()),
        (HeadKind::Ddl, Weights::bundled_ddl().unwrap()),
    ] {
        let config = EngineConfig {
            head: Some(head),
            ..Default::default()
        };
        let engine = Engine::with_gpu(common::gpu(), &weights, config).unwrap();
        let out = root.join(head.name());
        run_plan(&engine, &scene, &plan, None, &out, false).unwrap();
        let report = evaluate_dirs(&out, &dir, &EvalOptions::default()).unwrap();
        scores.push(report.total);
    }
    let (pm, ddl) = (&scores[0], &scores[1]);
    println!(
        "Wood2 view 1: MAE PatchmatchNet {:.2} mm, DDL {:.2} mm ({:.2}x, tolerance <= 0.9); boundary {:.2} vs {:.2} mm; bias {:+.2} vs {:+.2} mm",
        pm.mae(),
        ddl.mae(),
        ddl.mae() / pm.mae(),
        pm.boundary_mae(),
        ddl.boundary_mae(),
        pm.mean_signed(),
        ddl.mean_signed()
    );
    assert!(
        pm.predicted > 100_000 && ddl.predicted == pm.predicted,
        "both must cover the same pixels"
    );
    assert!(ddl.mae() <= 0.9 * pm.mae());
    assert!(ddl.boundary_mae() < pm.boundary_mae());
    let _ = std::fs::remove_dir_all(&root);
}
