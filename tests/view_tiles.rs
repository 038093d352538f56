//! Whole views in windows (issue 21, part 1): the tiled run of a view against the same view
//! run whole, on synthetic scenes with exact depth.
//!
//! PatchMatch is not exactly tile-invariant: its propagation and evaluation offsets are
//! learned, and its arg-max decisions flip under float rounding. So the rule is the one of
//! the whole network's parity (decisions and mean |diff| against the network's own noise
//! floor): the floor is the whole view against itself with its source images cropped by 8
//! columns (the same geometry, other rounding). The tiled maps must (1) differ from the
//! whole view's by a mean |diff| at most 4× that floor, and (2) lose no accuracy: their MAE
//! against the exact depth at most 2 % above the whole view's. Measured (2026-12-24):
//! PatchmatchNet's head at 1600x1200 in tiles of 800, mean |diff| 0.061 against a floor of
//! 0.018 (3.4x), MAE 0.5507 tiled against 0.5528 whole; the DDL head at 762x570 in tiles
//! of 256, 0.051 against 0.039 (1.3x), MAE 0.2718 against 0.2704.

mod common;

use common::gpu;
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::{HeadKind, Weights};
use ddlmvs::synth::{SynthParams, render_scene};
use ddlmvs::tensor::HostTensor;

fn scene(name: &str, seed: u64, (w, h): (usize, usize)) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("ddlmvs-viewtiles-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = SynthParams {
        seed,
        views: 3,
        width: w,
        height: h,
        lighting_changes: false,
        ..Default::default()
    };
    render_scene(&gpu(), &p).unwrap().write_mvsnet(&dir).unwrap();
    dir
}

/// The image with its first `x0` columns cut off (the camera moved to match).
fn crop_columns(x: &ImageInput, x0: usize) -> ImageInput {
    let (h, w) = (x.image.shape[1], x.image.shape[2]);
    let mut d = Vec::with_capacity(3 * h * (w - x0));
    for c in 0..3 {
        for y in 0..h {
            let r = (c * h + y) * w;
            d.extend_from_slice(&x.image.data[r + x0..r + w]);
        }
    }
    let mut camera = x.camera;
    camera.intrinsic[0][2] -= x0 as f32;
    ImageInput {
        image: HostTensor::new(vec![3, h, w - x0], d),
        camera,
    }
}

fn mean_abs(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.len() as f64
}

fn mae(d: &[f32], gt: &[f32]) -> f64 {
    let (s, n) = d
        .iter()
        .zip(gt)
        .filter(|(_, g)| **g > 0.0)
        .fold((0f64, 0usize), |(s, n), (x, g)| (s + (x - g).abs() as f64, n + 1));
    s / n as f64
}

fn check(head: HeadKind, size: (usize, usize), tile: usize) {
    let dir = scene(&format!("{head:?}-{}", size.0), 5, size);
    let weights = match head {
        HeadKind::Ddl => Weights::bundled_ddl(),
        HeadKind::PatchmatchNet => Weights::bundled_patchmatchnet(),
    }
    .unwrap();
    let config = EngineConfig {
        head: Some(head),
        ..Default::default()
    };
    let engine = Engine::with_gpu(gpu(), &weights, config).unwrap();
    let scene = Scene::open(&dir).unwrap();
    let views: Vec<ImageInput> = (0..3u32)
        .map(|i| {
            let (image, camera) = scene.load_network_image(i, None).unwrap();
            ImageInput { image, camera }
        })
        .collect();
    let whole = engine.infer(&views[0], &views[1..]).unwrap();
    let shifted: Vec<ImageInput> = views[1..].iter().map(|v| crop_columns(v, 8)).collect();
    let reference = engine.prepare(&views[0]).unwrap();
    let prepared: Vec<_> = shifted.iter().map(|v| engine.prepare(v).unwrap()).collect();
    let floor = engine
        .infer_window(&reference, &prepared.iter().collect::<Vec<_>>(), false)
        .unwrap();
    let tiled = engine.infer_tiled(&views[0], &views[1..], tile, &|_, _| {}).unwrap();
    let (_, _, gt) = read_pfm(&dir.join("depth_gt/00000000.pfm")).unwrap();
    let range = (views[0].camera.depth_max - views[0].camera.depth_min) as f64;
    let within =
        |a: &[f32], b: &[f32]| a.iter().zip(b).filter(|(x, y)| ((*x - *y).abs() as f64) <= 1e-3 * range).count() as f64 / a.len() as f64;
    let (d_tiled, d_floor) = (
        mean_abs(&tiled.depth.data, &whole.depth.data),
        mean_abs(&floor.depth.data, &whole.depth.data),
    );
    let (m_whole, m_tiled) = (mae(&whole.depth.data, &gt), mae(&tiled.depth.data, &gt));
    println!(
        "{head:?} {}x{} in tiles of {tile}: mean |tiled - whole| {d_tiled:.4} against the floor {d_floor:.4} (tolerance 4x); \
         within 0.1 % of the range: tiled {:.1} %, floor {:.1} %; MAE against exact depth: whole {m_whole:.4}, tiled {m_tiled:.4} (tolerance +2 %); \
         peak GPU memory whole {:.0} MiB, tiled {:.0} MiB",
        size.0,
        size.1,
        100.0 * within(&tiled.depth.data, &whole.depth.data),
        100.0 * within(&floor.depth.data, &whole.depth.data),
        whole.peak_gpu_bytes as f64 / 1048576.0,
        tiled.peak_gpu_bytes as f64 / 1048576.0,
    );
    assert_eq!(tiled.depth.shape, whole.depth.shape);
    assert_eq!(tiled.mixture.is_some(), head == HeadKind::Ddl);
    assert!(d_tiled <= 4.0 * d_floor, "tiling moves the depth more than rounding does");
    assert!(m_tiled <= 1.02 * m_whole, "tiling costs accuracy");
    assert!(
        tiled.peak_gpu_bytes < whole.peak_gpu_bytes,
        "windows should hold less than the whole view"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tiled_view_matches_the_whole_view_at_1600x1200() {
    check(HeadKind::PatchmatchNet, (1600, 1200), 800);
}

/// A size that is neither a multiple of the tile nor of 8 (the network rounds it to
/// 760x568 and back), with the DDL head's mixture pasted too.
#[test]
fn tiled_view_matches_the_whole_view_at_an_odd_size_with_the_ddl_head() {
    check(HeadKind::Ddl, (762, 570), 256);
}
