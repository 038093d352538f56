//! Benchmark: the convolution training kernels (src/nn/conv_train.rs) on
//! every convolution shape the DDL head trains (SPEC 4, 4.2), batch 4 on
//! 256x320 crops: time and GFLOP/s of forward, backward data and backward
//! weight, beside the inference forward (`Conv2d::to_gpu(..).record`, batch 1,
//! recorded 4 times) of the same layer. Fastest of `RUNS` warm runs each.
//! Run: `cargo bench --bench conv_train` (about a minute on lavapipe once
//! the shader cache is warm).

use std::time::Instant;

use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::nn::Shaped;
use ddlmvs::nn::conv::View;
use ddlmvs::nn::conv_train::{ConvBackwardData, ConvBackwardWeight, ConvForward, ConvGeom};
use ddlmvs::nn::fmap::{Fmap, ParamSlice};
use ddlmvs::nn::{Conv2d, ConvKind};

const BATCH: usize = 4;
const RUNS: usize = 2;

/// (name, layer, input height, input width) for a 256 x 320 crop.
fn layers() -> Vec<(&'static str, ConvGeom, usize, usize)> {
    let c3 = |i, o| ConvGeom::conv(i, o, 3, 1, 1, false);
    let c5 = |i, o| ConvGeom::conv(i, o, 5, 2, 2, false);
    vec![
        ("conv0", c3(3, 8), 256, 320),
        ("conv1", c3(1, 8), 128, 160),
        ("conv2", c3(8, 8), 128, 160),
        ("deconv", ConvGeom::transposed(8, 8), 128, 160),
        ("mlpconv0", c3(16, 16), 256, 320),
        ("mlpconv1", c5(16, 32), 256, 320),
        ("mlpconv2", c3(32, 32), 128, 160),
        ("mlpconv3", c5(32, 64), 128, 160),
        ("mlpconv4", c3(64, 64), 64, 80),
        ("mlpconv5", c5(64, 128), 64, 80),
        ("mlpconv6", c3(128, 128), 32, 40),
        ("mlpdeconv6", ConvGeom::transposed(128, 64), 32, 40),
        ("mlpdeconv4", ConvGeom::transposed(128, 32), 64, 80),
        ("mlpdeconv3", ConvGeom::transposed(64, 16), 128, 160),
        ("mlpconvOut", ConvGeom::conv(32, 6, 1, 1, 0, true), 256, 320),
    ]
}

fn noise(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 8) as f32 / 16777216.0 - 0.5
        })
        .collect()
}

fn param(g: &Gpu, data: &[f32]) -> ParamSlice {
    let buf = g.buffer(data.len() as u64 * 4);
    g.queue.write_buffer(buf.raw(), 0, bytemuck::cast_slice(data));
    ParamSlice::new(buf, 0, data.len())
}

/// CPU time of all threads of this process (lavapipe's workers included), seconds.
fn cpu_seconds() -> f64 {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").into_iter().flatten().flatten() {
        if let Ok(s) = std::fs::read_to_string(task.path().join("schedstat")) {
            ns += s.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        }
    }
    ns as f64 * 1e-9
}

/// (wall, CPU) seconds of a list: the fastest of RUNS warm runs each (after
/// one run that compiles and warms up). On a shared machine the wall time
/// includes waiting for a core; the CPU time does not.
fn time(g: &Gpu, list: &CommandList) -> (f64, f64) {
    g.prepare(list).unwrap();
    g.run(list).unwrap();
    let mut best = (f64::INFINITY, f64::INFINITY);
    for _ in 0..RUNS {
        let (t, c) = (Instant::now(), cpu_seconds());
        g.run(list).unwrap();
        best = (best.0.min(t.elapsed().as_secs_f64()), best.1.min(cpu_seconds() - c));
    }
    best
}

/// The inference layer of the same shape (weights [cout][cin][k][k] either kind).
fn inference_list(g: &Gpu, geom: &ConvGeom, h: usize, w: usize) -> (CommandList, Vec<ddlmvs::gpu::GpuTensor>) {
    let conv = Conv2d::new(
        "bench",
        geom.cin,
        geom.cout,
        geom.kind,
        false,
        noise(geom.weight_len(), 7),
        vec![0.0; geom.cout],
    );
    let gc = conv.to_gpu(g);
    let (oh, ow) = geom.out_size(h, w);
    let x = g.upload(&[geom.cin, h, w], &noise(geom.cin * h * w, 9));
    let y = g.tensor(&[geom.cout, oh, ow]);
    let mut list = CommandList::new();
    for _ in 0..BATCH {
        gc.record(g, &mut list, View::chw(&x), h, w, View::chw(&y));
    }
    (list, vec![x, y])
}

fn main() {
    let g = Gpu::new().expect("no GPU adapter");
    let only = std::env::var("CONV_TRAIN_LAYERS").ok();
    println!("device: {}", g.adapter_name);
    println!("batch {BATCH}, 256x320 crops; fastest of {RUNS} warm runs; GFLOP = 2 x MACs of one pass");
    println!("per pass: wall ms, GFLOP/s by wall time, and GFLOP per CPU-second of this process (the wall rate of an uncontended run)");
    println!(
        "{:<11} {:<19} {:>6} | {:^20} | {:^20} | {:^20} | {:^20}",
        "layer", "shape", "GFLOP", "forward", "backward data", "backward weight", "inference fwd"
    );
    let mut totals = [(0f64, 0f64); 4];
    let mut total_gflop = 0.0;
    let cell = |gflop: f64, (wall, cpu): (f64, f64)| format!(" | {:>7.1} {:>5.1} {:>5.1}", wall * 1e3, gflop / wall, gflop / cpu);
    for (name, geom, h, w) in layers() {
        if only.as_ref().is_some_and(|o| !o.split(',').any(|n| n == name)) {
            continue;
        }
        let (oh, ow) = geom.out_size(h, w);
        let x = Fmap::upload(&g, BATCH, geom.cin, h, w, &noise(BATCH * geom.cin * h * w, 1));
        let dy = Fmap::upload(&g, BATCH, geom.cout, oh, ow, &noise(BATCH * geom.cout * oh * ow, 2));
        let y = Fmap::new(&g, BATCH, geom.cout, oh, ow);
        let dx = Fmap::new(&g, BATCH, geom.cin, h, w);
        let wt = param(&g, &noise(geom.weight_len(), 3));
        let dw = param(&g, &vec![0.0; geom.weight_len()]);
        let (bias, db) = if geom.bias {
            (Some(param(&g, &noise(geom.cout, 4))), Some(param(&g, &vec![0.0; geom.cout])))
        } else {
            (None, None)
        };
        let mut fwd = CommandList::new();
        geom.record_forward(
            &g,
            &mut fwd,
            name,
            &ConvForward {
                x: &x,
                weight: &wt,
                bias: bias.as_ref(),
                y: &y,
            },
        );
        let mut bwd_data = CommandList::new();
        geom.record_backward_data(
            &g,
            &mut bwd_data,
            name,
            &ConvBackwardData {
                dy: &dy,
                weight: &wt,
                dx: &dx,
                accumulate: false,
            },
        );
        let mut bwd_weight = CommandList::new();
        geom.record_backward_weight(
            &g,
            &mut bwd_weight,
            name,
            &ConvBackwardWeight {
                x: &x,
                dy: &dy,
                dw: &dw,
                db: db.as_ref(),
            },
        );
        let (infer, _keep) = inference_list(&g, &geom, h, w);
        let gflop = 2.0 * geom.macs(BATCH, h, w) as f64 / 1e9;
        total_gflop += gflop;
        let secs = [time(&g, &fwd), time(&g, &bwd_data), time(&g, &bwd_weight), time(&g, &infer)];
        let kind = match geom.kind {
            ConvKind::Conv { k, stride, .. } => format!("k{k}s{stride}"),
            ConvKind::Transposed => "T".to_string(),
        };
        let shape = format!("{}->{} {kind} {h}x{w}", geom.cin, geom.cout);
        let mut line = format!("{name:<11} {shape:<19} {gflop:>6.3}");
        for (t, s) in totals.iter_mut().zip(secs) {
            *t = (t.0 + s.0, t.1 + s.1);
            line += &cell(gflop, s);
        }
        println!("{line}");
    }
    let mut line = format!("{:<11} {:<19} {total_gflop:>6.3}", "total", "");
    for t in totals {
        line += &cell(total_gflop, t);
    }
    println!("{line}");
    let step = (totals[0].0 + totals[1].0 + totals[2].0, totals[0].1 + totals[1].1 + totals[2].1);
    println!(
        "CPU time / wall time: {:.2} (cores this process kept busy on average)",
        step.1 / step.0
    );
    println!(
        "RESULT conv_train_step_seconds {:.3} wall, {:.3} CPU (forward + backward data + backward weight of these layers, batch {BATCH}, 256x320)",
        step.0, step.1
    );
}
