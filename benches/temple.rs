//! Benchmark: the 16 temple views (640x480, 4 source views, files written),
//! whole scene with cold caches (a fresh child process with empty Mesa and
//! ddlmvs caches) and warm (in-process runs), the DDL head's whole scene
//! (warm), and per kernel group, the convolutions against the device's FMA
//! peak measured in the same run.
//! Run: `cargo bench --bench temple` (needs ../shared). Environment:
//! `DDLMVS_BENCH_COLD=0` skips the cold run (it costs minutes),
//! `DDLMVS_BENCH_RUNS=N` warm PatchmatchNet runs (default 3),
//! `DDLMVS_BENCH_DDL_RUNS=N` warm DDL-head runs (default 1, 0 skips).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use ddlmvs::cli::infer::{RunSummary, plan_views, run_plan};
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::gpu::peak::{PeakFma, bracketing_peak, measure_fma_peak};
use ddlmvs::gpu::probe::FmaRounding;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::{HeadKind, Weights};

/// Set in the child process that runs the cold scene.
const CHILD_ENV: &str = "DDLMVS_BENCH_COLD_CHILD";

type Plan = Vec<(u32, Vec<u32>)>;

/// Figures for the final tables: (name, value, conditions), and per kernel
/// group (label, seconds, GFLOP/s, share of the peak).
#[derive(Default)]
struct Table(Vec<(String, String, String)>, Vec<[String; 4]>);

impl Table {
    /// Prints `RESULT name value` and keeps the row for the table.
    fn add(&mut self, name: &str, value: f64, digits: usize, note: &str) {
        println!("RESULT {name} {value:.digits$}");
        self.0.push((name.to_string(), format!("{value:.digits$}"), note.to_string()));
    }
    fn print_markdown(&self) {
        println!("\n| figure | value | conditions |\n|---|---|---|");
        for (n, v, c) in &self.0 {
            println!("| {n} | {v} | {c} |");
        }
        println!("\n| kernel group (one view) | seconds | GFLOP/s | of FMA peak |\n|---|---:|---:|---:|");
        for [l, s, g, r] in &self.1 {
            println!("| {l} | {s} | {g} | {r} |");
        }
    }
}

fn env_count(key: &str, default: usize) -> usize {
    std::env::var(key).ok().and_then(|v| v.parse().ok()).unwrap_or(default).max(1)
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    let (scene_dir, weights) = (root.join("data/temple"), root.join("weights/patchmatchnet/params_000007.ckpt"));
    if !scene_dir.exists() || !weights.exists() {
        println!("skipped: ../shared/data/temple or the PatchmatchNet checkpoint is missing");
        return;
    }
    if std::env::var_os(CHILD_ENV).is_some() {
        cold_child(&scene_dir, &weights);
        return;
    }
    let mut table = Table::default();
    // The cold child runs first, while this process holds no device.
    if std::env::var("DDLMVS_BENCH_COLD").is_ok_and(|v| v.trim() == "0") {
        println!("cold run skipped (DDLMVS_BENCH_COLD=0)");
    } else {
        cold_parent(&mut table);
    }
    let t = Instant::now();
    let engine = Engine::new(&Weights::load(&weights).unwrap(), EngineConfig::default()).unwrap();
    println!("device: {}", engine.gpu.adapter_name);
    table.add(
        "warm_engine_seconds",
        t.elapsed().as_secs_f64(),
        2,
        "device, weights (warm process)",
    );
    let scene = Scene::open(&scene_dir).unwrap();
    let plan = plan_views(&scene, None, 4).unwrap();
    warm_scene(&engine, &scene, &plan, &mut table);
    kernel_groups(&engine, &scene, &plan, &mut table);
    let gpu = engine.gpu.clone();
    drop(engine);
    if std::env::var("DDLMVS_BENCH_DDL_RUNS").is_ok_and(|v| v.trim() == "0") {
        println!("DDL head skipped (DDLMVS_BENCH_DDL_RUNS=0)");
    } else {
        ddl_scene(gpu, &scene, &plan, &mut table);
    }
    table.print_markdown();
}

/// The child: a fresh process with empty caches, as `ddlmvs infer` would run
/// (engine, then every view with compilation ahead of the first).
fn cold_child(scene_dir: &Path, weights: &Path) {
    let out = PathBuf::from(std::env::var_os(CHILD_ENV).unwrap());
    let t = Instant::now();
    let engine = Engine::new(&Weights::load(weights).unwrap(), EngineConfig::default()).unwrap();
    let engine_s = t.elapsed().as_secs_f64();
    let scene = Scene::open(scene_dir).unwrap();
    let plan = plan_views(&scene, None, 4).unwrap();
    let s = run_plan(&engine, &scene, &plan, None, &out, false).unwrap();
    println!("cold child: {s}");
    let views = s.seconds - s.compile.seconds;
    println!("RESULT cold_engine_seconds {engine_s:.2}");
    println!("RESULT cold_compile_seconds {:.2}", s.compile.seconds);
    println!("RESULT cold_compile_pipelines {}", s.compile.pipelines);
    println!("RESULT cold_views_seconds {views:.2}");
    println!("RESULT cold_seconds_per_view {:.3}", views / s.views.max(1) as f64);
    println!("RESULT cold_in_process_seconds {:.2}", t.elapsed().as_secs_f64());
}

/// Re-runs this binary as the cold child with fresh, empty cache folders;
/// adds the child's figures and the process's wall time to `table`.
fn cold_parent(table: &mut Table) {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let dir = std::env::temp_dir().join(format!("ddlmvs-bench-cold-{}-{stamp}", std::process::id()));
    for sub in ["mesa", "ddlmvs", "out"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    println!("cold run: a fresh process with empty caches in {} (minutes)...", dir.display());
    let t = Instant::now();
    let child = Command::new(std::env::current_exe().unwrap())
        .env(CHILD_ENV, dir.join("out"))
        .env("MESA_SHADER_CACHE_DIR", dir.join("mesa"))
        .env("MESA_SHADER_CACHE_DISABLE", "true")
        .env("DDLMVS_CACHE_DIR", dir.join("ddlmvs"))
        .output()
        .unwrap();
    let wall = t.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&child.stdout);
    print!("{stdout}");
    assert!(
        child.status.success(),
        "cold child failed ({}): {}",
        child.status,
        String::from_utf8_lossy(&child.stderr)
    );
    let note = |name: &str| match name {
        "cold_engine_seconds" => "device, weights, fresh process",
        "cold_compile_seconds" => "every pipeline, empty Mesa and ddlmvs caches",
        "cold_compile_pipelines" => "distinct pipelines compiled",
        "cold_views_seconds" => "16 views after compilation",
        "cold_seconds_per_view" => "16 views after compilation",
        _ => "in the child, engine to last file",
    };
    for line in stdout.lines() {
        let mut it = line.split_whitespace();
        if let (Some("RESULT"), Some(name), Some(v)) = (it.next(), it.next(), it.next()) {
            let digits = v.split_once('.').map_or(0, |(_, d)| d.len());
            table.0.push((
                name.to_string(),
                format!("{:.digits$}", v.parse::<f64>().unwrap()),
                note(name).into(),
            ));
        }
    }
    table.add("cold_process_seconds", wall, 2, "whole scene, fresh process start to exit");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Warm whole-scene runs: compiled ahead (warm caches), one warm-up view,
/// then `DDLMVS_BENCH_RUNS` runs of all views; min, median and max per view.
fn warm_scene(engine: &Engine, scene: &Scene, plan: &Plan, table: &mut Table) {
    let out = std::env::temp_dir().join("ddlmvs-bench-temple");
    let (image, _) = scene.load_network_image(plan[0].0, None).unwrap();
    let compiled = engine.precompile((image.shape[1], image.shape[2]), plan[0].1.len()).unwrap();
    println!("warm caches: {compiled}");
    table.add(
        "warm_compile_seconds",
        compiled.seconds,
        2,
        "every pipeline, warm Mesa and ddlmvs caches",
    );
    let t = Instant::now();
    run_plan(engine, scene, &plan[..1], None, &out, false).unwrap();
    println!("warm-up (1 view after compilation): {:.2} s", t.elapsed().as_secs_f64());
    // Timings on a shared 2-core VM vary by +-20 % from run to run (and more
    // between processes), so the scene is run several times: min and median.
    let runs = env_count("DDLMVS_BENCH_RUNS", 3);
    let mut scene_s = Vec::new();
    for run in 0..runs {
        let t = Instant::now();
        let summary = run_plan(engine, scene, plan, None, &out, false).unwrap();
        scene_s.push(t.elapsed().as_secs_f64());
        println!("whole scene, run {}: {summary}", run + 1);
    }
    scene_s.sort_by(f64::total_cmp);
    let n = plan.len() as f64;
    let cond = format!("{} views, median of {runs} runs", plan.len());
    table.add("warm_scene_seconds", scene_s[runs / 2], 2, &cond);
    table.add("warm_seconds_per_view", scene_s[runs / 2] / n, 3, &cond);
    table.add("warm_seconds_per_view_min", scene_s[0] / n, 3, &format!("fastest of {runs} runs"));
    table.add(
        "warm_seconds_per_view_max",
        scene_s[runs - 1] / n,
        3,
        &format!("slowest of {runs} runs"),
    );
}

/// Per kernel group on one view (FeatureNet on one image), each group timed
/// on its own, fastest of 3; GFLOP/s and the ratio to the FMA peak measured
/// just before and just after (the larger reading).
fn kernel_groups(engine: &Engine, scene: &Scene, plan: &Plan, table: &mut Table) {
    let load = |id: u32| {
        let (image, camera) = scene.load_network_image(id, None).unwrap();
        engine.prepare(&ImageInput { image, camera }).unwrap()
    };
    let (r, srcs) = &plan[0];
    let reference = load(*r);
    let sources: Vec<_> = srcs.iter().map(|&s| load(s)).collect();
    let src_refs: Vec<_> = sources.iter().collect();
    let before = measure_fma_peak(&engine.gpu).unwrap();
    let feat = fastest_of_three(|| engine.profile_features(&reference).unwrap());
    let view = fastest_of_three(|| engine.profile_view(&reference, &src_refs).unwrap());
    let after = measure_fma_peak(&engine.gpu).unwrap();
    let (peak, warning) = bracketing_peak(&before, &after);
    println!(
        "\nFMA peak (the larger of the readings before and after the kernel groups, {:.1} and {:.1}): {peak}",
        before.gflops, after.gflops
    );
    if let Some(w) = &warning {
        println!("warning: {w}");
    }
    let fused = match peak.rounding {
        FmaRounding::Fused => "fused",
        FmaRounding::Unfused => "not fused here: a multiply and an add",
    };
    let note = format!(
        "fp32, {} accumulators, 2 FLOP per fma ({fused}); larger of 2 readings",
        peak.shape.label()
    );
    table.add("fma_peak_gflops", peak.gflops, 1, &note);
    table.add("fma_peak_gflops_before", before.gflops, 1, "reading before the kernel groups");
    table.add("fma_peak_gflops_after", after.gflops, 1, "reading after the kernel groups");
    println!("per kernel group (one view; FeatureNet for one image; fastest of 3):");
    println!("{:<22} {:>9} {:>9} {:>8}", "kernel", "seconds", "GFLOP/s", "of peak");
    let mut conv = (0.0, 0u64);
    let groups = feat
        .iter()
        .map(|(l, s, m)| (format!("featurenet.{l}"), *s, *m))
        .chain(view.iter().map(|(l, s, m)| (l.to_string(), *s, *m)));
    for (label, secs, macs) in groups {
        group_line(&label, secs, macs, &peak, table);
        if label.ends_with("conv") {
            conv.0 += secs;
            conv.1 += macs;
        }
    }
    let gf = 2.0 * conv.1 as f64 / conv.0 / 1e9;
    println!("convolutions: {:.2} GFLOP in {:.3} s", 2.0 * conv.1 as f64 / 1e9, conv.0);
    table.add("conv_gflops", gf, 1, "all convolution groups of one view");
    table.add("conv_peak_ratio", gf / peak.gflops, 3, "conv_gflops / fma_peak_gflops");
}

/// One kernel group's line and RESULT figures (GFLOP/s and peak ratio for
/// groups that count multiply-accumulates).
fn group_line(label: &str, secs: f64, macs: u64, peak: &PeakFma, table: &mut Table) {
    let name = format!("group_{}", label.replace('.', "_"));
    println!("RESULT {name}_seconds {secs:.4}");
    let (gf, ratio) = if macs > 0 {
        let gf = 2.0 * macs as f64 / secs / 1e9;
        println!("RESULT {name}_gflops {gf:.1}");
        println!("RESULT {name}_peak_ratio {:.3}", gf / peak.gflops);
        (format!("{gf:.1}"), format!("{:.1} %", 100.0 * gf / peak.gflops))
    } else {
        ("-".into(), "-".into())
    };
    println!("{label:<22} {secs:>9.4} {gf:>9} {ratio:>8}");
    table.1.push([label.to_string(), format!("{secs:.4}"), gf, ratio]);
}

/// The DDL head (`--head ddl`: bundled DDL-MVS weights) over the same views,
/// on the same device: compiled ahead, one warm-up view, then
/// `DDLMVS_BENCH_DDL_RUNS` whole-scene runs.
fn ddl_scene(gpu: std::sync::Arc<ddlmvs::gpu::Gpu>, scene: &Scene, plan: &Plan, table: &mut Table) {
    let config = EngineConfig {
        head: Some(HeadKind::Ddl),
        ..EngineConfig::default()
    };
    let engine = Engine::with_gpu(gpu, &Weights::bundled_ddl().unwrap(), config).unwrap();
    let out = std::env::temp_dir().join("ddlmvs-bench-temple-ddl");
    let (image, _) = scene.load_network_image(plan[0].0, None).unwrap();
    let compiled = engine.precompile((image.shape[1], image.shape[2]), plan[0].1.len()).unwrap();
    println!("\nDDL head: {compiled} (besides the ones shared with PatchmatchNet)");
    run_plan(&engine, scene, &plan[..1], None, &out, false).unwrap();
    let runs = env_count("DDLMVS_BENCH_DDL_RUNS", 1);
    let mut scene_s = Vec::new();
    for run in 0..runs {
        let t = Instant::now();
        let summary: RunSummary = run_plan(&engine, scene, plan, None, &out, false).unwrap();
        scene_s.push(t.elapsed().as_secs_f64());
        println!("DDL head, whole scene, run {}: {summary}", run + 1);
    }
    scene_s.sort_by(f64::total_cmp);
    let cond = format!("--head ddl, {} views, warm, median of {runs} runs", plan.len());
    table.add("ddl_scene_seconds", scene_s[runs / 2], 2, &cond);
    table.add("ddl_seconds_per_view", scene_s[runs / 2] / plan.len() as f64, 3, &cond);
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
