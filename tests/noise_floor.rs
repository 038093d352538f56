//! How far float round-off alone moves the network: the temple view 0 run
//! against itself with every input pixel scaled by (1 + 1.2e-7), about one
//! ulp. Every depth map must stay within the parity rule; the printed
//! stage-1 score and confidence agreement is the noise floor that the
//! reference comparison (tests/parity_patchmatchnet.rs) cannot beat.

mod common;

use common::{fixture, gpu, max_diff, share_within};
use ddlmvs::engine::{Engine, EngineConfig, ImageInput, ViewResult};
use ddlmvs::io::scene::Scene;
use ddlmvs::model::Weights;

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn one_ulp_input_change_keeps_depths_and_sets_the_confidence_noise_floor() {
    let (Some(w), Some(dir)) = (fixture("weights/patchmatchnet/params_000007.ckpt"), fixture("data/temple")) else {
        return;
    };
    let eng = Engine::with_gpu(gpu(), &Weights::load(&w).unwrap(), EngineConfig::default()).unwrap();
    let scene = Scene::open(&dir).unwrap();
    let cam = scene.view(0).unwrap().camera;
    let range = cam.depth_max - cam.depth_min;
    let run = |scale: f32| {
        let p: Vec<_> = [0u32, 9, 1, 8, 13]
            .iter()
            .map(|&i| {
                let (mut image, camera) = scene.load_network_image(i, None).unwrap();
                image.data.iter_mut().for_each(|v| *v *= scale);
                eng.prepare(&ImageInput { image, camera }).unwrap()
            })
            .collect();
        eng.infer_view(&p[0], &p[1..].iter().collect::<Vec<_>>(), true).unwrap()
    };
    let (a, b) = (run(1.0), run(1.0 + 1.2e-7));
    let get = |r: &ViewResult, n: &str| r.tensors.iter().find(|(k, _)| k == n).unwrap().1.data.clone();
    for n in [
        "patchmatch3.iter1.depth",
        "patchmatch2.iter0.depth",
        "patchmatch2.iter1.depth",
        "patchmatch1.iter0.depth",
    ] {
        let share = share_within(&get(&a, n), &get(&b, n), 1e-3 * range);
        println!(
            "{n:26} {:.3} % within 0.1 % of the range (max diff {:.2e})",
            share * 100.0,
            max_diff(&get(&a, n), &get(&b, n)).0
        );
        assert!(share >= 0.995, "{n} unstable under one-ulp noise");
    }
    let depth = share_within(&a.depth.data, &b.depth.data, 1e-3 * range);
    println!("refined depth              {:.3} %", depth * 100.0);
    assert!(depth >= 0.995);
    for n in ["patchmatch2.score", "patchmatch1.score"] {
        println!(
            "{n:26} {:.3} % within 1e-3 (noise floor)",
            share_within(&get(&a, n), &get(&b, n), 1e-3) * 100.0
        );
    }
    println!(
        "confidence                 {:.3} % within 1e-3 (noise floor)",
        share_within(&a.confidence.data, &b.confidence.data, 1e-3) * 100.0
    );
}
