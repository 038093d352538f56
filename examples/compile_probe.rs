//! Compile-time probe: the pipelines of one demo view (320x240, 4 sources)
//! compiled by `Gpu::prepare_specs` on a fresh context, with the thread count
//! from DDLMVS_COMPILE_THREADS; then one timed run of a view.
//! cargo run --release --example compile_probe
use std::time::Instant;

use ddlmvs::engine::{Engine, EngineConfig};
use ddlmvs::model::Weights;

fn main() -> ddlmvs::Result<()> {
    let engine = Engine::new(&Weights::load_or_bundled(None)?, EngineConfig::default())?;
    let specs = engine.kernels_for((240, 320), 4)?;
    let t = Instant::now();
    let stats = engine.gpu.prepare_specs(&specs)?;
    println!(
        "RESULT {stats}; wall {:.2} s; {} specs recorded",
        t.elapsed().as_secs_f64(),
        specs.len()
    );
    Ok(())
}
