//! Whole-scene inference through the library entry points the CLI uses:
//! feature reuse across views, outputs on disk, deterministic and seeded
//! initialisation, and sizes that are not multiples of 8.

mod common;

use std::path::PathBuf;

use common::{fixture, gpu};
use ddlmvs::HostTensor;
use ddlmvs::cli::infer::{plan_views, run_plan};
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::Weights;
use ddlmvs::nn::resize::{Filter, cpu_resize};

fn engine(seed: Option<u32>) -> Option<Engine> {
    let w = fixture("weights/patchmatchnet/params_000007.ckpt")?;
    Some(Engine::with_gpu(gpu(), &Weights::load(&w).unwrap(), EngineConfig::default().with_seed(seed)).unwrap())
}

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-infer-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn scene_run_reuses_features_and_writes_outputs() {
    let (Some(eng), Some(dir)) = (engine(None), fixture("data/temple")) else {
        return;
    };
    let scene = Scene::open(&dir).unwrap();
    // views 0, 9, 10: 0 and 10 share their sources 9 and 1 (pair.txt), so 4 images serve 3 views
    let plan = plan_views(&scene, Some("0,9-10"), 2).unwrap();
    let distinct: std::collections::BTreeSet<u32> = plan
        .iter()
        .flat_map(|(r, s)| std::iter::once(*r).chain(s.iter().copied()))
        .collect();
    let out = out_dir("reuse");
    let summary = run_plan(&eng, &scene, &plan, Some(160), &out, true).unwrap();
    println!("{summary}; plan {plan:?}; {} distinct images", distinct.len());
    assert_eq!(
        summary.feature_extractions,
        distinct.len(),
        "each image's features are computed once"
    );
    assert!(summary.feature_extractions < plan.iter().map(|(_, s)| s.len() + 1).sum::<usize>());
    for (r, _) in &plan {
        let (w, h, d) = read_pfm(&out.join(format!("depth_est/{r:08}.pfm"))).unwrap();
        let (_, _, c) = read_pfm(&out.join(format!("confidence/{r:08}.pfm"))).unwrap();
        let cam = scene.view(*r).unwrap().camera;
        let in_range = d
            .iter()
            .filter(|v| **v >= cam.depth_min * 0.99 && **v <= cam.depth_max * 1.01)
            .count();
        println!("view {r}: {w}x{h}, {in_range} of {} depths inside the cam.txt range", d.len());
        assert_eq!((w, h), (160, 120));
        assert!(in_range as f64 >= 0.99 * d.len() as f64);
        assert!(c.iter().all(|v| (0.0..=1.0 + 1e-5).contains(v)));
        for p in ["depth", "confidence"] {
            assert!(out.join(format!("preview/{r:08}_{p}.png")).exists());
        }
        let t = ddlmvs::io::safetensors_io::load_safetensors(&out.join(format!("tensors/{r:08}.safetensors"))).unwrap();
        for name in [
            "feature.stage1",
            "patchmatch3.iter1.depth",
            "patchmatch1.score",
            "patchmatch2.view_weights",
            "depth",
            "confidence",
        ] {
            assert!(t.get(name).is_some(), "dump lacks {name}");
        }
    }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn fixed_jitter_is_reproducible_and_seeds_change_the_start() {
    let (Some(fixed), Some(seeded), Some(dir)) = (engine(None), engine(Some(7)), fixture("data/temple")) else {
        return;
    };
    let scene = Scene::open(&dir).unwrap();
    let load = |e: &Engine, id: u32| {
        let (image, camera) = scene.load_network_image(id, Some(160)).unwrap();
        e.prepare(&ImageInput { image, camera }).unwrap()
    };
    let run = |e: &Engine| {
        let (r, s) = (load(e, 0), [load(e, 9), load(e, 1)]);
        e.infer_view(&r, &[&s[0], &s[1]], true).unwrap()
    };
    let (a, b, c) = (run(&fixed), run(&fixed), run(&seeded));
    assert_eq!(a.depth.data, b.depth.data, "fixed jitter must give identical depth maps");
    let init = |r: &ddlmvs::engine::ViewResult| {
        r.tensors
            .iter()
            .find(|(n, _)| n == "patchmatch3.iter0.depth")
            .unwrap()
            .1
            .data
            .clone()
    };
    let moved = init(&a).iter().zip(init(&c)).filter(|(x, y)| **x != *y).count();
    let range = scene.view(0).unwrap().camera.depth_max - scene.view(0).unwrap().camera.depth_min;
    let close = common::share_within(&a.depth.data, &c.depth.data, 0.02 * range);
    println!(
        "seeded vs fixed: {moved} stage-3 start depths differ; final depths within 2 % of the range on {:.1} % of pixels",
        close * 100.0
    );
    assert!(moved > 0, "a seed must change the stratified initialisation");
    assert!(close > 0.8, "seeded and fixed runs should mostly agree after refinement");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn sizes_not_multiple_of_8_round_trip() {
    let (Some(eng), Some(path)) = (engine(None), fixture("reference/patchmatchnet/temple_view03_max320.safetensors")) else {
        return;
    };
    let r: std::collections::BTreeMap<String, HostTensor> = ddlmvs::io::safetensors_io::load_safetensors(&path)
        .unwrap()
        .into_vec()
        .into_iter()
        .collect();
    let imgs = &r["images"];
    let (h, w) = (imgs.shape[2], imgs.shape[3]);
    let inputs = |(nh, nw): (usize, usize)| -> Vec<ImageInput> {
        let (sx, sy) = (nw as f32 / w as f32, nh as f32 / h as f32);
        (0..5)
            .map(|v| {
                let n = 3 * h * w;
                let img = cpu_resize(&imgs.data[v * n..(v + 1) * n], 3, (h, w), (nh, nw), Filter::Bilinear);
                // K's rows 0 and 1 times sx and sy, as the reference code scales them
                let camera = common::reference_camera(&r, v).scaled(sx, sy);
                ImageInput {
                    image: HostTensor::new(vec![3, nh, nw], img),
                    camera,
                }
            })
            .collect()
    };
    let run = |ins: &[ImageInput]| {
        let p: Vec<_> = ins.iter().map(|i| eng.prepare(i).unwrap()).collect();
        (
            p[0].network_size(),
            eng.infer_view(&p[0], &p[1..].iter().collect::<Vec<_>>(), false).unwrap(),
        )
    };
    // 163 x 124 rounds (half to even) to 160 x 128; the network runs there and
    // the depth is resized back bilinearly, the confidence by nearest.
    let odd = (124usize, 163usize);
    let (net, a) = run(&inputs(odd));
    assert_eq!(net, (128, 160));
    assert_eq!(
        (a.depth.shape.clone(), a.confidence.shape.clone()),
        (vec![odd.0, odd.1], vec![odd.0, odd.1])
    );
    // the same by hand: the engine's own bilinear resize of each image and
    // scaling of K to 160 x 128, a run there, then the resize back
    let by_hand: Vec<ImageInput> = inputs(odd)
        .into_iter()
        .map(|mut i| {
            i.image = HostTensor::new(vec![3, 128, 160], cpu_resize(&i.image.data, 3, odd, (128, 160), Filter::Bilinear));
            for c in 0..3 {
                i.camera.intrinsic[0][c] *= 160.0 / odd.1 as f32;
                i.camera.intrinsic[1][c] *= 128.0 / odd.0 as f32;
            }
            i
        })
        .collect();
    let (_, b) = run(&by_hand);
    let back = cpu_resize(&b.depth.data, 1, (128, 160), odd, Filter::Bilinear);
    let range = r["depth_max"].data[0] - r["depth_min"].data[0];
    let same = common::share_within(&a.depth.data, &back, 1e-3 * range);
    let conf_back = cpu_resize(&b.confidence.data, 1, (128, 160), odd, Filter::Nearest);
    let conf_same = common::share_within(&a.confidence.data, &conf_back, 1e-3);
    println!(
        "163x124 via rounding vs by hand: depth {:.2} % within 0.1 % of the range, confidence {:.2} % within 1e-3",
        same * 100.0,
        conf_same * 100.0
    );
    assert!(same > 0.99 && conf_same > 0.99);
}
