//! Benchmark: the device's fp32 multiply-add throughput (shaders/probe/fma_peak.wgsl):
//! every body shape tried, in interleaved rounds, then the shape that
//! `measure_fma_peak` uses. Run: `cargo bench --bench peak`
//! (`DDLMVS_BENCH_RUNS=N` rounds, default 3).

use ddlmvs::gpu::Gpu;
use ddlmvs::gpu::peak::{FMA_ITERS, FMA_SHAPES, measure_fma, measure_fma_peak};

fn main() {
    let g = Gpu::new().unwrap();
    println!("device: {}", g.adapter_name);
    let rounds: usize = std::env::var("DDLMVS_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
        .max(1);
    println!("body shapes, GFLOP/s ({FMA_ITERS} iterations per chain, warm, fastest of 7 runs; {rounds} interleaved rounds):");
    let mut best = vec![0.0f64; FMA_SHAPES.len()];
    for round in 0..rounds {
        let mut line = format!("  round {}:", round + 1);
        for (b, &shape) in best.iter_mut().zip(FMA_SHAPES) {
            let p = measure_fma(&g, shape).unwrap();
            *b = b.max(p.gflops);
            line.push_str(&format!("  {} {:.1}", shape.label(), p.gflops));
        }
        println!("{line}");
    }
    for (b, shape) in best.iter().zip(FMA_SHAPES) {
        println!("  best {:<10} {b:.1} GFLOP/s", shape.label());
    }
    let peak = measure_fma_peak(&g).unwrap();
    println!("peak (measure_fma_peak): {peak}");
    println!("RESULT fma_peak_gflops {:.1}", peak.gflops);
}
