//! Compile-time probe: the pipelines of one demo view (320x240, 4 sources).
//! `cargo run --release --example compile_probe [-- MODE]`, MODE:
//! * `prepare` (default): `Gpu::prepare_specs` on a fresh context with
//!   DDLMVS_COMPILE_THREADS threads (DDLMVS_COMPILE_LOG=1 adds the phases);
//! * `naga`: only naga's parse + validate of every spec, on 1 then 2 threads,
//!   wall and CPU seconds: whether this machine gives the process two cores.
use std::time::Instant;

use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::gpu::compile::parallel_map;
use ddlmvs::gpu::registry::parse_and_validate;
use ddlmvs::model::Weights;

fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<f64> = rest.split_whitespace().filter_map(|x| x.parse().ok()).collect();
    if f.len() > 12 { (f[10] + f[11]) / 100.0 } else { 0.0 }
}

fn main() -> ddlmvs::Result<()> {
    let engine = Engine::new(&Weights::load_or_bundled(None)?, EngineConfig::default())?;
    let mut specs = engine.kernels_for((240, 320), 4)?;
    let mode = std::env::args().nth(1).unwrap_or_else(|| "prepare".into());
    if mode == "naga" {
        specs.dedup_by_key(|s| s.key());
        let sources: Vec<String> = specs.iter().map(|s| s.source()).collect();
        for threads in [1, 2, 1, 2] {
            let (t, c) = (Instant::now(), cpu_seconds());
            for _ in 0..3 {
                parallel_map(&sources, threads, |src| parse_and_validate(src).map(|_| ()).unwrap());
            }
            let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
            println!(
                "RESULT naga x3 over {} kernels, {threads} thread(s): wall {wall:.2} s, cpu {cpu:.2} s, cpu/wall {:.2}",
                sources.len(),
                cpu / wall
            );
        }
        return Ok(());
    }
    let t = Instant::now();
    let stats = engine.gpu.prepare_specs(&specs)?;
    println!(
        "RESULT {stats}; wall {:.2} s; {} specs recorded",
        t.elapsed().as_secs_f64(),
        specs.len()
    );
    Ok(())
}
