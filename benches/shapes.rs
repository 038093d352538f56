//! Benchmark for issue 12: inference kernels with their image-size values read
//! at run time (a uniform block, one pipeline for every size) against the
//! same kernels with those values baked in as constants (one pipeline per
//! size, as before), in one process.
//!
//! Records the whole inference of one reference view against four sources
//! (FeatureNet on five images, PatchMatch stages 3-1, PatchmatchNet's and the
//! DDL head) in both forms, then:
//! * compile time: pipelines of the run-time form at a first and a second
//!   image size, and of the baked form;
//! * kernel time: per template, the runs of consecutive dispatches of that
//!   template, the two forms interleaved (A B, then B A), summed per
//!   repetition; medians over the repetitions.
//!
//! Run: `cargo bench --bench shapes` (DDLMVS_BENCH_SIZE=WxH, default 320x240;
//! DDLMVS_BENCH_REPS, default 5; DDLMVS_BENCH_ONLY=resize,pm_score to time some
//! templates only; DDLMVS_BENCH_REPEAT=n to run each run of dispatches n times
//! in one submission; DDLMVS_BENCH_COMPILE_SPLIT=1 with
//! MESA_SHADER_CACHE_DISABLE=true: compile time per template only). Uses the bundled PatchmatchNet weights and a
//! freshly initialised DDL head: timings do not depend on the weights' values.

use std::collections::BTreeMap;
use std::time::Instant;

use ddlmvs::fusion::{DepthView, Fuser, FusionParams};
use ddlmvs::gpu::registry::set_bake_shapes;
use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::io::camera::Camera;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{HeadKind, NetworkConfig, PatchmatchNet, Weights};
use ddlmvs::train::init::init_head;
use ddlmvs::train::rng::Rng;

// shared with the stage_backward bench, which uses its other helper
#[allow(dead_code)]
#[path = "../tests/common/pinhole.rs"]
mod pinhole;

/// The benchmark's pinhole camera for a `w` x `h` image, `dx` to the side.
fn camera(w: usize, h: usize, dx: f32) -> Camera {
    pinhole::pinhole_camera(w, h, dx, (2.0, 8.0))
}

/// The whole inference of one view at `w` x `h`, both heads, on `images`.
fn record(gpu: &Gpu, nets: &[PatchmatchNet], images: &[GpuTensor], w: usize, h: usize) -> CommandList {
    let mut list = CommandList::new();
    let views: Vec<PreparedView> = images
        .iter()
        .enumerate()
        .map(|(i, image)| PreparedView {
            image: image.clone(),
            features: nets[0].feature.record(gpu, &mut list, image),
            camera: camera(w, h, 0.05 * i as f32),
        })
        .collect();
    let sources: Vec<&PreparedView> = views[1..].iter().collect();
    for net in nets {
        let cfg = NetworkConfig {
            propagate_stage3_first: net.head_kind().propagate_stage3_first(),
            ..NetworkConfig::default()
        };
        net.record_view(gpu, &mut list, &views[0], &sources, &cfg, None).unwrap();
    }
    list
}

fn images(gpu: &Gpu, w: usize, h: usize) -> Vec<GpuTensor> {
    let mut rng = Rng::new(11);
    (0..5)
        .map(|_| {
            let data: Vec<f32> = (0..3 * h * w).map(|_| rng.uniform_f32()).collect();
            gpu.upload(&[3, h, w], &data)
        })
        .collect()
}

/// Compiles the list's pipelines; seconds.
fn compile(gpu: &Gpu, list: &CommandList) -> f64 {
    let t = Instant::now();
    gpu.prepare(list).unwrap();
    t.elapsed().as_secs_f64()
}

/// Runs of consecutive dispatches of one template: (template, start, end).
fn segments(list: &CommandList) -> Vec<(&'static str, usize, usize)> {
    let d = &list.dispatches;
    let mut out = Vec::new();
    let mut i = 0;
    while i < d.len() {
        let mut j = i;
        while j < d.len() && d[j].kernel.name == d[i].kernel.name {
            j += 1;
        }
        out.push((d[i].kernel.name, i, j));
        i = j;
    }
    out
}

/// Runs dispatches `a..b` of `list`, `repeat` times over in one submission; seconds per time.
fn run_part(gpu: &Gpu, list: &CommandList, a: usize, b: usize, repeat: usize) -> f64 {
    let part = CommandList {
        dispatches: (0..repeat).flat_map(|_| list.dispatches[a..b].iter().cloned()).collect(),
    };
    let t = Instant::now();
    gpu.run(&part).unwrap();
    t.elapsed().as_secs_f64() / repeat as f64
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn parse_size() -> (usize, usize) {
    let s = std::env::var("DDLMVS_BENCH_SIZE").unwrap_or_else(|_| "320x240".into());
    let (w, h) = s.split_once('x').expect("DDLMVS_BENCH_SIZE is WxH");
    (w.parse().unwrap(), h.parse().unwrap())
}

fn main() {
    let (w, h) = parse_size();
    let reps: usize = std::env::var("DDLMVS_BENCH_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    // each run of dispatches this many times over in one submission (less submission overhead)
    let repeat: usize = std::env::var("DDLMVS_BENCH_REPEAT").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let gpu = Gpu::new().unwrap();
    println!("device: {}", gpu.adapter_name);
    let mut pairs = Weights::bundled_patchmatchnet().unwrap().tensors;
    pairs.extend(init_head(&mut Rng::new(7)).into_vec());
    let weights = Weights::from_pairs(pairs);
    let nets: Vec<PatchmatchNet> = [HeadKind::PatchmatchNet, HeadKind::Ddl]
        .iter()
        .map(|&k| PatchmatchNet::load_with_head(&weights, &gpu, Some(k)).unwrap())
        .collect();
    let imgs = images(&gpu, w, h);
    let (w2, h2) = (w * 2, h * 2);
    let imgs2 = images(&gpu, w2, h2);

    set_bake_shapes(false);
    let run_time = record(&gpu, &nets, &imgs, w, h);
    let run_time2 = record(&gpu, &nets, &imgs2, w2, h2);
    set_bake_shapes(true);
    let baked = record(&gpu, &nets, &imgs, w, h);
    set_bake_shapes(false);
    let distinct = |l: &CommandList| {
        l.dispatches
            .iter()
            .map(|d| d.kernel.key())
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    };
    // lavapipe compiles a pipeline's code at its first dispatch: a list's
    // compile time is its first run less its second
    let first_runs = |what: &str, l: &CommandList| {
        let t0 = compile(&gpu, l);
        let t = Instant::now();
        gpu.run(l).unwrap();
        let first = t.elapsed().as_secs_f64();
        let t = Instant::now();
        gpu.run(l).unwrap();
        let second = t.elapsed().as_secs_f64();
        println!(
            "RESULT compile_{what}_s {:.1} ({} pipelines; create {t0:.1} s, first run {first:.1} s, second {second:.1} s)",
            t0 + first - second,
            distinct(l)
        );
    };
    if std::env::var("DDLMVS_BENCH_COMPILE_SPLIT").is_ok() {
        println!("run-time sizes:");
        compile_split(&gpu, &run_time);
        println!("baked sizes:");
        compile_split(&gpu, &baked);
        return;
    }
    if std::env::var("DDLMVS_BENCH_ONLY").is_err() {
        first_runs(&format!("runtime_first_size_{w}x{h}"), &run_time);
        first_runs(&format!("runtime_second_size_{w2}x{h2}"), &run_time2);
        first_runs(&format!("baked_{w}x{h}"), &baked);
    }
    drop(run_time2);

    let segs = segments(&run_time);
    assert_eq!(segs, segments(&baked), "the two forms record the same dispatches");
    // DDLMVS_BENCH_ONLY=resize,pm_score times only those templates
    let only: Option<Vec<String>> = std::env::var("DDLMVS_BENCH_ONLY")
        .ok()
        .map(|v| v.split(',').map(str::to_string).collect());
    let segs: Vec<_> = segs
        .into_iter()
        .filter(|(n, _, _)| only.as_ref().is_none_or(|o| o.iter().any(|x| x == n)))
        .collect();
    // warm-up: one run of each
    gpu.run(&baked).unwrap();
    gpu.run(&run_time).unwrap();
    let mut per: BTreeMap<&str, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for r in 0..reps {
        let mut sums: BTreeMap<&str, (f64, f64)> = BTreeMap::new();
        for &(name, a, b) in &segs {
            let (ta, tb) = if r % 2 == 0 {
                let ta = run_part(&gpu, &baked, a, b, repeat);
                (ta, run_part(&gpu, &run_time, a, b, repeat))
            } else {
                let tb = run_part(&gpu, &run_time, a, b, repeat);
                (run_part(&gpu, &baked, a, b, repeat), tb)
            };
            let e = sums.entry(name).or_default();
            e.0 += ta;
            e.1 += tb;
        }
        for (name, (a, b)) in sums {
            let e = per.entry(name).or_default();
            e.0.push(a);
            e.1.push(b);
        }
    }
    println!("\nper template, {w}x{h}, one view of both heads (median of {reps} interleaved repetitions):");
    println!("{:<20} {:>10} {:>10} {:>8}", "template", "baked ms", "run-time", "ratio");
    let (mut ta, mut tb) = (0.0, 0.0);
    for (name, (a, b)) in per.iter_mut() {
        let (ma, mb) = (median(a), median(b));
        ta += ma;
        tb += mb;
        println!("{name:<20} {:>10.1} {:>10.1} {:>8.3}", ma * 1e3, mb * 1e3, mb / ma);
    }
    println!("{:<20} {:>10.1} {:>10.1} {:>8.3}", "total", ta * 1e3, tb * 1e3, tb / ta);
    println!("RESULT runtime_over_baked {:.3}", tb / ta);
    if only.is_none() {
        fusion(gpu.clone(), w2, h2, reps);
    }
}

/// Compile time per template (run with an empty shader cache,
/// `MESA_SHADER_CACHE_DISABLE=true`): the first run of each run of
/// dispatches less its second run, summed per template.
fn compile_split(gpu: &Gpu, list: &CommandList) {
    let only = std::env::var("DDLMVS_BENCH_ONLY").ok();
    let segs: Vec<_> = segments(list)
        .into_iter()
        .filter(|(n, _, _)| only.as_ref().is_none_or(|o| o.split(',').any(|x| x == *n)))
        .collect();
    let first: Vec<f64> = segs.iter().map(|&(_, a, b)| run_part(gpu, list, a, b, 1)).collect();
    let mut per: BTreeMap<&str, f64> = BTreeMap::new();
    for (i, &(name, a, b)) in segs.iter().enumerate() {
        *per.entry(name).or_default() += first[i] - run_part(gpu, list, a, b, 1);
    }
    let pipelines = |name: &str| {
        let keys: std::collections::BTreeSet<String> = list
            .dispatches
            .iter()
            .filter(|d| d.kernel.name == name)
            .map(|d| d.kernel.key())
            .collect();
        keys.len()
    };
    let mut rows: Vec<(&str, f64)> = per.into_iter().collect();
    rows.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap());
    println!("compile time per template (first run less second):");
    let mut total = 0.0;
    for (name, t) in rows {
        total += t;
        println!("{name:<20} {:>3} pipelines {t:>7.1} s", pipelines(name));
    }
    println!("total {total:.1} s");
}

/// Fusion of one reference against four sources at `w` x `h` (fuse_reproject,
/// fuse_final; uploads, read-back and the host's point extraction included),
/// the two forms interleaved.
fn fusion(gpu: std::sync::Arc<Gpu>, w: usize, h: usize, reps: usize) {
    let params = FusionParams {
        geo_views: 2,
        ..FusionParams::default()
    };
    let fuser = Fuser::new(gpu, params).unwrap();
    let mut rng = Rng::new(5);
    let views: Vec<DepthView> = (0..5)
        .map(|i| DepthView {
            name: format!("view{i}"),
            camera: camera(w, h, 0.05 * i as f32),
            width: w,
            height: h,
            depth: (0..w * h).map(|_| 4.0 + 0.01 * rng.uniform_f32()).collect(),
            confidence: vec![0.9; w * h],
            colors: vec![128; 3 * w * h],
        })
        .collect();
    let sources: Vec<&DepthView> = views[1..].iter().collect();
    let fuse = |bake: bool| {
        set_bake_shapes(bake);
        let t = Instant::now();
        let cloud = fuser.fuse_view(&views[0], &sources).unwrap();
        set_bake_shapes(false);
        (t.elapsed().as_secs_f64(), cloud)
    };
    fuse(true);
    fuse(false);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for r in 0..reps {
        let order = if r % 2 == 0 { [true, false] } else { [false, true] };
        for bake in order {
            let (t, _) = fuse(bake);
            if bake { a.push(t) } else { b.push(t) }
        }
    }
    let (ma, mb) = (median(&mut a), median(&mut b));
    println!(
        "fusion, 1 reference + 4 sources at {w}x{h}: baked {:.1} ms, run-time {:.1} ms, ratio {:.3} (median of {reps})",
        ma * 1e3,
        mb * 1e3,
        mb / ma
    );
}
