//! Fusion time of the 16 temple views (reference/fusion/temple, the thresholds of
//! the reference: photo 0.5, 2 views, 1 px, 1 %). Prints seconds; PatchmatchNet's
//! numpy fusion takes about 4 s for the same work.
//!
//! `cargo bench --bench fusion` (add `-- --cpu` to time the plain-Rust twin too).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use ddlmvs::cli::fuse::fuse_scene;
use ddlmvs::fusion::load::DepthDir;
use ddlmvs::fusion::{DepthView, Fuser, FusionParams};
use ddlmvs::gpu::Gpu;
use ddlmvs::io::scene::Scene;

fn main() {
    let shared = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared"));
    let (refdir, data) = (shared.join("reference/fusion/temple"), shared.join("data/temple"));
    if !refdir.is_dir() || !data.is_dir() {
        println!("skipped: {} or {} not found", refdir.display(), data.display());
        return;
    }
    let with_cpu = std::env::args().any(|a| a == "--cpu");
    let scene = Scene::open(&data).unwrap();
    let params = FusionParams {
        geo_views: 2,
        ..FusionParams::default()
    };
    let gpu = Gpu::new().unwrap();
    println!("device: {}", gpu.adapter_name);
    let fuser = Fuser::new(gpu, params).unwrap();

    // warm-up: compiles the pipelines
    fuse_scene(&fuser, &scene, &refdir, None, false, false).unwrap();
    let mut best_io = f64::MAX;
    let mut points = 0;
    for _ in 0..3 {
        let t = Instant::now();
        let (cloud, _) = fuse_scene(&fuser, &scene, &refdir, None, false, false).unwrap();
        best_io = best_io.min(t.elapsed().as_secs_f64());
        points = cloud.len();
    }
    println!("fusion of 16 temple views incl. reading PFM/PNG: {best_io:.3} s (best of 3), {points} points");

    // in memory: the library API on preloaded depth maps
    let mut dir = DepthDir::new(&scene, &refdir);
    let views: HashMap<u32, DepthView> = scene.pairs.iter().map(|(r, _)| (*r, dir.reference(*r).unwrap())).collect();
    let get = |id: u32| views.get(&id).ok_or_else(|| ddlmvs::Error::Invalid(format!("no view {id}")));
    let mut best = f64::MAX;
    for _ in 0..3 {
        let t = Instant::now();
        let cloud = fuser.fuse_all(&scene.pairs, get, |_, _| Ok(())).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
        assert_eq!(cloud.len(), points);
    }
    println!(
        "fusion of 16 temple views, depth maps in memory (GPU): {best:.3} s (best of 3), {:.1} ms per view",
        1e3 * best / 16.0
    );
    if with_cpu {
        let cpu = Fuser::cpu(params).unwrap();
        let t = Instant::now();
        let cloud = cpu.fuse_all(&scene.pairs, get, |_, _| Ok(())).unwrap();
        println!(
            "same on the CPU twin (1 thread): {:.3} s, {} points",
            t.elapsed().as_secs_f64(),
            cloud.len()
        );
    }
}
