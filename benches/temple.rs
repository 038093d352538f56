//! Benchmark: PatchmatchNet over the 16 temple views (640x480, 4 source views),
//! seconds per view and per stage, and GFLOP/s of the convolution kernels.
//! Run: `cargo bench --bench temple` (needs ../shared).

use std::path::Path;
use std::time::Instant;

use ddlmvs::cli::infer::{plan_views, run_plan};
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::io::scene::Scene;
use ddlmvs::model::Weights;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    let (scene_dir, weights) = (root.join("data/temple"), root.join("weights/patchmatchnet/params_000007.ckpt"));
    if !scene_dir.exists() || !weights.exists() {
        println!("skipped: ../shared/data/temple or the PatchmatchNet checkpoint is missing");
        return;
    }
    let engine = Engine::new(&Weights::load(&weights).unwrap(), EngineConfig::default()).unwrap();
    println!("device: {}", engine.gpu.adapter_name);
    let scene = Scene::open(&scene_dir).unwrap();
    let plan = plan_views(&scene, None, 4).unwrap();
    let out = std::env::temp_dir().join("ddlmvs-bench-temple");

    // Every pipeline of a view of this size, compiled at once before any view runs.
    let (image, _) = scene.load_network_image(plan[0].0, None).unwrap();
    let compiled = engine.precompile((image.shape[1], image.shape[2]), plan[0].1.len()).unwrap();
    println!("RESULT temple_compile {compiled}");
    let t = Instant::now();
    run_plan(&engine, &scene, &plan[..1], None, &out, false).unwrap();
    println!("warm-up (1 view after compilation): {:.2} s", t.elapsed().as_secs_f64());

    // Timings on a shared 2-core VM vary by +-20 % from run to run (and more
    // between processes), so the scene is run several times: min and median.
    let runs: usize = std::env::var("DDLMVS_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
        .max(1);
    let mut per_view = Vec::new();
    for run in 0..runs {
        let t = Instant::now();
        let summary = run_plan(&engine, &scene, &plan, None, &out, false).unwrap();
        per_view.push(t.elapsed().as_secs_f64() / plan.len() as f64);
        println!("whole scene, run {}: {summary}", run + 1);
    }
    per_view.sort_by(f64::total_cmp);
    println!(
        "RESULT seconds_per_view min {:.3} median {:.3} max {:.3} ({} runs of {} views, features of each image extracted once)",
        per_view[0],
        per_view[per_view.len() / 2],
        per_view[per_view.len() - 1],
        runs,
        plan.len()
    );

    // Per stage, one view, each kernel group timed on its own (adds sync overhead).
    let load = |id: u32| {
        let (image, camera) = scene.load_network_image(id, None).unwrap();
        engine.prepare(&ImageInput { image, camera }).unwrap()
    };
    let (r, srcs) = &plan[0];
    let reference = load(*r);
    let sources: Vec<_> = srcs.iter().map(|&s| load(s)).collect();
    let src_refs: Vec<_> = sources.iter().collect();
    let feat = fastest_of_three(|| engine.profile_features(&reference).unwrap());
    let view = fastest_of_three(|| engine.profile_view(&reference, &src_refs).unwrap());
    println!("\nper kernel group (one view; FeatureNet for one image; fastest of 3):");
    println!("{:<22} {:>9} {:>9}", "kernel", "seconds", "GFLOP/s");
    let mut conv = (0.0, 0u64);
    for (label, secs, macs) in feat
        .iter()
        .map(|(l, s, m)| (format!("featurenet.{l}"), *s, *m))
        .chain(view.iter().map(|(l, s, m)| (l.to_string(), *s, *m)))
    {
        let gf = if macs > 0 {
            format!("{:.1}", 2.0 * macs as f64 / secs / 1e9)
        } else {
            "-".into()
        };
        println!("{label:<22} {secs:>9.4} {gf:>9}");
        if label.ends_with("conv") {
            conv.0 += secs;
            conv.1 += macs;
        }
    }
    println!(
        "RESULT conv_gflops {:.1} ({:.2} GFLOP in {:.3} s)",
        2.0 * conv.1 as f64 / conv.0 / 1e9,
        2.0 * conv.1 as f64 / 1e9,
        conv.0
    );
}

/// Runs a profile three times and keeps each kernel group's fastest time.
fn fastest_of_three(mut profile: impl FnMut() -> Vec<(&'static str, f64, u64)>) -> Vec<(&'static str, f64, u64)> {
    let mut best = profile();
    for _ in 0..2 {
        for (b, n) in best.iter_mut().zip(profile()) {
            b.1 = b.1.min(n.1);
        }
    }
    best
}
