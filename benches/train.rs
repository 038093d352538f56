//! Benchmark: one training step of the DDL head (issue 9) at batch 4 on
//! 256x320 crops: steps per second, and time and GFLOP/s of the forward,
//! loss, backward and optimizer parts, beside the inference forward of the
//! same layers (`DdlHead` + front end, BatchNorm folded, 4 crops one by one).
//! Then the whole network's step (issue 19): the backbone's part of
//! `train-step --full` (FeatureNet's five calls, the three PatchMatch stages,
//! their depth terms and the whole backward; the head's part is the step above)
//! at batch 2 of 320x240 and of 640x512 (the paper's crop), 4 source views, the
//! bundled weights and random images: time, counted GFLOP/s and peak device memory.
//! Run: `cargo bench --bench train` (DDLMVS_TRAIN_BENCH=BxHxW to change the head's
//! shape; DDLMVS_TRAIN_BENCH_WHOLE=0 to skip the whole network's step).

use std::collections::BTreeMap;
use std::time::Instant;

use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::model::Weights;
use ddlmvs::model::ddl_head::DdlHead;
use ddlmvs::model::refinement::RefinementFront;
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::nn::fmap::ParamSlice;
use ddlmvs::nn::reduce::record_fill;
use ddlmvs::train::adam::{Adam, AdamConfig};
use ddlmvs::train::backbone_step::{BackboneInputs, Reach, record_backbone_step};
use ddlmvs::train::full_step::upload_featurenet;
use ddlmvs::train::head::{BACKWARD, FORWARD, HeadParams, LOSS, TrainGraph};
use ddlmvs::train::init::init_head;
use ddlmvs::train::loss::LossConfig;
use ddlmvs::train::rng::Rng;
use ddlmvs::train::stage_train_gpu::upload_stage_params;

// shared with the shapes bench, which uses its other helper
#[allow(dead_code)]
#[path = "../tests/common/pinhole.rs"]
mod pinhole;

/// The fastest of `runs` runs of `list`, in seconds (the list compiled and warm).
fn best_of(g: &Gpu, list: &CommandList, runs: usize) -> f64 {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            g.run(list).unwrap();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn fastest(g: &Gpu, list: &CommandList, runs: usize) -> Vec<(&'static str, f64, u64)> {
    let mut best: Vec<(&'static str, f64, u64)> = Vec::new();
    for _ in 0..runs {
        for (l, s, m) in g.run_timed(list).unwrap() {
            match best.iter_mut().find(|e| e.0 == l) {
                Some(e) => e.1 = e.1.min(s),
                None => best.push((l, s, m)),
            }
        }
    }
    best
}

/// The backbone's step of the whole network at batch `b` of `w` x `h`.
fn whole_step(g: &Gpu, (b, h, w): (usize, usize, usize)) {
    let views = 5;
    let mut sd = StateDict::new();
    for (name, t) in Weights::bundled_ddl().unwrap().tensors {
        sd.insert(name, t);
    }
    let mut rng = Rng::new(3);
    let mut random = |n: usize, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| lo + (hi - lo) * rng.uniform_f32()).collect() };
    let images: Vec<Fmap> = (0..views)
        .map(|_| Fmap::upload(g, b, 3, h, w, &random(b * 3 * h * w, 0.0, 1.0)))
        .collect();
    let truth: Vec<(Fmap, Fmap)> = (1..=3)
        .map(|s| {
            let (hs, ws) = (h >> s, w >> s);
            let gt = Fmap::upload(g, b, 1, hs, ws, &random(b * hs * ws, 1.1, 1.9));
            (gt, Fmap::upload(g, b, 1, hs, ws, &vec![1.0; b * hs * ws]))
        })
        .collect();
    let proj = pinhole::side_by_side(b, views, (h / 2, w / 2));
    let (dmin, dmax) = (vec![1.0f32; b], vec![2.0f32; b]);
    let inp = BackboneInputs {
        images: &images,
        proj: [&proj[0], &proj[1], &proj[2]],
        depth_min: &dmin,
        depth_max: &dmax,
        jitter: 0.5,
        truth: std::array::from_fn(|k| (&truth[k].0, &truth[k].1)),
        update_running: false,
        reach: Reach::FeatureNet,
    };
    let ((feat, _), stages) = (upload_featurenet(g, &sd).unwrap(), upload_stage_params(g, &sd).unwrap());
    g.reset_peak();
    let t = Instant::now();
    let mut list = CommandList::new();
    let _step = record_backbone_step(g, &mut list, (&feat, &stages), &inp, &LossConfig::default()).unwrap();
    let record = t.elapsed().as_secs_f64();
    g.prepare(&list).unwrap();
    g.run(&list).unwrap();
    let runs = 2;
    let best = best_of(g, &list, runs);
    let macs = list.total_macs();
    println!(
        "RESULT whole_backbone_step_seconds {best:.3} (batch {b} of {w}x{h}, {} sources; fastest of {runs}; recording {record:.2} s, {} dispatches; \
         {:.1} counted GFLOP/s; peak device memory {:.0} MiB, every binding within {} MiB)",
        views - 1,
        list.dispatches.len(),
        2.0 * macs as f64 / best / 1e9,
        g.peak_bytes() as f64 / 1048576.0,
        g.max_binding_bytes() >> 20
    );
}

fn main() {
    let (b, h, w) = std::env::var("DDLMVS_TRAIN_BENCH")
        .ok()
        .and_then(|s| {
            let v: Vec<usize> = s.split('x').filter_map(|x| x.parse().ok()).collect();
            (v.len() == 3).then(|| (v[0], v[1], v[2]))
        })
        .unwrap_or((4, 256, 320));
    let g = Gpu::new().unwrap();
    println!("device: {}", g.adapter_name);
    let mut rng = Rng::new(1);
    let head: BTreeMap<_, _> = init_head(&mut rng).into_vec().into_iter().collect();
    let hp = HeadParams::upload(&g, &head).unwrap();
    let t = Instant::now();
    let graph = TrainGraph::record(&g, &hp, b, h, w, &LossConfig::default(), true).unwrap();
    let adam = Adam::new(&g, AdamConfig::default());
    let mut opt = CommandList::new();
    let zeros = |list: &mut CommandList| {
        let buf = g.buffer(hp.n_params as u64 * 4);
        record_fill(&g, list, "adam", &buf, 0, hp.n_params, 0.0);
        ParamSlice::new(buf, 0, hp.n_params)
    };
    let (m, v) = (zeros(&mut opt), zeros(&mut opt));
    g.run(&opt).unwrap();
    let mut opt = CommandList::new();
    adam.record_step(&g, &mut opt, &hp.all_params(), &hp.all_grads(), &m, &v);
    adam.set_step(&g, 1);
    let n = b * h * w;
    let image: Vec<f32> = (0..3 * n).map(|_| rng.uniform_f32()).collect();
    let depth: Vec<f32> = (0..n / 4).map(|_| 400.0 + 200.0 * rng.uniform_f32()).collect();
    let gt: Vec<f32> = (0..n).map(|_| 400.0 + 200.0 * rng.uniform_f32()).collect();
    let mask = vec![1.0f32; n];
    let range: Vec<f32> = (0..b).flat_map(|_| [400.0f32, 200.0]).collect();
    graph.write_inputs(&g, &image, &depth, &gt, &mask, &range).unwrap();
    let mut step = graph.list.clone();
    step.append(opt.clone());
    g.prepare(&step).unwrap();
    println!(
        "recording + compiling the step: {:.2} s ({} dispatches)",
        t.elapsed().as_secs_f64(),
        step.dispatches.len()
    );
    g.run(&step).unwrap();
    let runs = 3;
    let best = best_of(&g, &step, runs);
    println!("RESULT train_step_seconds {best:.3} (batch {b} of {w}x{h}, fastest of {runs}, one submission)");
    println!("RESULT train_steps_per_second {:.3}", 1.0 / best);
    let parts = fastest(&g, &step, runs);
    println!("\n{:<16} {:>9} {:>9} {:>9}", "part", "GFLOP", "seconds", "GFLOP/s");
    for (label, secs, macs) in &parts {
        let gf = 2.0 * *macs as f64 / 1e9;
        let rate = if *macs > 0 { format!("{:.1}", gf / secs) } else { "-".into() };
        println!("{label:<16} {gf:>9.2} {secs:>9.3} {rate:>9}");
    }
    let get = |l: &str| parts.iter().find(|p| p.0 == l).map(|p| (p.1, p.2)).unwrap_or((0.0, 0));
    let (fs, fm) = get(FORWARD);
    let (bs, bm) = get(BACKWARD);
    let (ls, _) = get(LOSS);
    let (os, _) = get("adam");
    println!("RESULT train_forward_gflops {:.1}", 2.0 * fm as f64 / fs / 1e9);
    println!("RESULT train_backward_gflops {:.1}", 2.0 * bm as f64 / bs / 1e9);
    println!("RESULT train_loss_seconds {ls:.4}");
    println!("RESULT train_optimizer_seconds {os:.4} ({} parameters)", hp.n_params);

    // inference forward of the same layers, BatchNorm folded, one crop at a time
    let weights = Weights::from_pairs(hp.download(&g).unwrap());
    let front = RefinementFront::load(&weights, &g).unwrap();
    let ddl = DdlHead::load(&weights, &g).unwrap();
    let img = g.upload(&[3, h, w], &image[..3 * h * w]);
    let d1 = g.upload(&[h / 2, w / 2], &depth[..h * w / 4]);
    let r = g.uniform(bytemuck::cast_slice(&[400.0f32, 200.0, 0.0, 0.0]));
    let mut inf = CommandList::new();
    for _ in 0..b {
        let f = front.record(&g, &mut inf, &img, &d1, &r);
        let _ = ddl.record(&g, &mut inf, &f, &r);
    }
    g.prepare(&inf).unwrap();
    g.run(&inf).unwrap();
    let best_inf = best_of(&g, &inf, runs);
    let im = inf.total_macs();
    println!(
        "RESULT inference_forward_gflops {:.1} (same layers, BatchNorm folded, {b} crops of {w}x{h}: {:.3} s, {:.2} GFLOP)",
        2.0 * im as f64 / best_inf / 1e9,
        best_inf,
        2.0 * im as f64 / 1e9
    );
    if std::env::var("DDLMVS_TRAIN_BENCH_WHOLE").as_deref() != Ok("0") {
        println!();
        for shape in [(2, 240, 320), (2, 512, 640)] {
            whole_step(&g, shape);
        }
    }
}
