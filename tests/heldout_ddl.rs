//! The bundled trained DDL head against PatchmatchNet's refinement on a held-out
//! synthetic scene (seed 1012: seeds 1000 and above are never trained on, and 1000–1001
//! were watched during training, so the test and the README's table stay above them).
//! Same views and sources, each model with its own weights (the bundled DDL-MVS backbone
//! was fine-tuned end to end); the DDL model must have the lower MAE and the lower
//! boundary MAE (measured 0.3884 against 0.4801 m, −19.1 %).

use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::eval::heldout::compare_engines;
use ddlmvs::model::{HeadKind, Weights};
use ddlmvs::synth::{SynthParams, render_scene};

mod common;

#[test]
fn trained_ddl_head_beats_patchmatchnet_on_a_held_out_scene() {
    let gpu = common::gpu();
    let dir = std::env::temp_dir().join(format!("ddlmvs_heldout_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = SynthParams {
        seed: 1012,
        views: 4,
        width: 320,
        height: 240,
        lighting_changes: true,
        ..Default::default()
    };
    render_scene(&gpu, &p).unwrap().write_mvsnet(&dir).unwrap();
    let pm = Engine::with_gpu(
        gpu.clone(),
        &Weights::bundled_patchmatchnet().unwrap(),
        EngineConfig {
            head: Some(HeadKind::PatchmatchNet),
            ..Default::default()
        },
    )
    .unwrap();
    let ddl = Engine::with_gpu(gpu.clone(), &Weights::bundled_ddl().unwrap(), EngineConfig::default()).unwrap();
    assert_eq!(ddl.head(), HeadKind::Ddl, "the bundled DDL weights must select the DDL head");
    let scores = compare_engines(&[&pm, &ddl], &dir, 3, &mut |_, _| Ok(())).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let (a, b) = (&scores[0].depth, &scores[1].depth);
    let edge = scores[1].edges.as_ref().expect("the DDL head gives an edge map");
    println!(
        "seed 1012, 4 views 320x240: MAE PatchmatchNet {:.4} vs DDL {:.4} ({:+.1} %); boundary MAE {:.4} vs {:.4} ({:+.1} %); smooth {:.4} vs {:.4}; edge F1 at 0.5 {:.3}, best {:.3}",
        a.mae(),
        b.mae(),
        100.0 * (b.mae() - a.mae()) / a.mae(),
        a.boundary_mae(),
        b.boundary_mae(),
        100.0 * (b.boundary_mae() - a.boundary_mae()) / a.boundary_mae(),
        a.smooth_mae(),
        b.smooth_mae(),
        edge.score().f1,
        edge.best_f1().f1
    );
    assert!(
        a.predicted > 100_000 && b.predicted == a.predicted,
        "both must cover the same pixels"
    );
    assert!(b.mae() < a.mae(), "DDL MAE {} is not below PatchmatchNet's {}", b.mae(), a.mae());
    assert!(
        b.boundary_mae() < a.boundary_mae(),
        "DDL boundary MAE {} is not below PatchmatchNet's {}",
        b.boundary_mae(),
        a.boundary_mae()
    );
}
