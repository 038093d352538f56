//! Benchmark: the DDL-MVS refinement head (SPEC 4.2, after the shared front
//! end) on one 640x480 view: seconds per view, GFLOP/s, and a per-layer split
//! with each layer's ratio to the device's FMA peak, measured in the same run.
//! Run: `cargo bench --bench ddl_head` (needs ../shared for the head weights).

use std::path::Path;
use std::time::Instant;

use ddlmvs::gpu::peak::{bracketing_peak, measure_fma_peak};
use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::io::safetensors_io::load_weights;
use ddlmvs::model::Weights;
use ddlmvs::model::ddl_head::{DdlHead, DdlLayers};
use ddlmvs::model::refinement::FrontOutputs;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    let wp = root.join("reference/ddl/ddl_head_seed23.weights.safetensors");
    if !wp.exists() {
        println!("skipped: {} is missing", wp.display());
        return;
    }
    let weights = Weights::from_pairs(load_weights(&wp).unwrap().into_vec());
    let layers = DdlLayers::load(&weights).unwrap();
    let g = Gpu::new().unwrap();
    println!("device: {}", g.adapter_name);
    let (h, w) = (480usize, 640usize);
    let mut s = 0x2545F491u32;
    let mut rnd = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s >> 8) as f32 / 16777216.0
            })
            .collect()
    };
    let front = FrontOutputs {
        up: g.upload(&[8, h, w], &rnd(8 * h * w)),
        image: g.upload(&[8, h, w], &rnd(8 * h * w)),
        depth_norm: g.upload(&[h / 2, w / 2], &rnd(h * w / 4)),
    };
    let range = g.uniform(bytemuck::cast_slice(&[500.0f32, 160.0, 0.0, 0.0]));
    let head = DdlHead::from_layers(&layers, &g);
    let mut list = CommandList::new();
    let _out = head.record(&g, &mut list, &front, &range);
    let macs = list.total_macs();
    println!(
        "head: {:.2} GMAC = {:.2} GFLOP per {w}x{h} view, {} dispatches",
        macs as f64 / 1e9,
        2.0 * macs as f64 / 1e9,
        list.dispatches.len()
    );

    let compiled = g.prepare(&list).unwrap();
    println!("{compiled}");
    println!("RESULT ddl_head_compile_seconds {:.2}", compiled.seconds);
    println!("RESULT ddl_head_compile_pipelines {}", compiled.pipelines);
    let t = Instant::now();
    g.run(&list).unwrap();
    println!("first run (after compilation): {:.2} s", t.elapsed().as_secs_f64());
    let before = measure_fma_peak(&g).unwrap();
    let runs = 3;
    let t = Instant::now();
    for _ in 0..runs {
        g.run(&list).unwrap();
    }
    let dt = t.elapsed().as_secs_f64() / runs as f64;
    println!("RESULT ddl_head_seconds_per_view {dt:.3} ({w}x{h}, warm, mean of {runs} runs, one submission each)");
    let head_gflops = 2.0 * macs as f64 / dt / 1e9;
    println!("RESULT ddl_head_gflops {head_gflops:.1}");

    // Per layer: consecutive dispatches of one kernel instance are one layer's blocks.
    let rows = per_layer(&g, &list);
    let after = measure_fma_peak(&g).unwrap();
    let (peak, warning) = bracketing_peak(&before, &after);
    println!(
        "FMA peak (the larger of the readings before and after the head, {:.1} and {:.1}): {peak}",
        before.gflops, after.gflops
    );
    if let Some(w) = &warning {
        println!("warning: {w}");
    }
    println!("RESULT fma_peak_gflops {:.1}", peak.gflops);
    println!("RESULT ddl_head_peak_ratio {:.3}", head_gflops / peak.gflops);
    println!(
        "\nper layer (each timed on its own, adds sync overhead; of peak: GFLOP/s / {:.1}):",
        peak.gflops
    );
    println!("{:<44} {:>9} {:>9} {:>9} {:>8}", "kernel", "GFLOP", "seconds", "GFLOP/s", "of peak");
    let mut total = 0.0;
    for (name, gflop, secs) in rows {
        total += secs;
        let (gfs, ratio) = if gflop > 0.0 {
            (
                format!("{:.1}", gflop / secs),
                format!("{:.1} %", 100.0 * gflop / secs / peak.gflops),
            )
        } else {
            ("-".into(), "-".into())
        };
        println!("{name:<44} {gflop:>9.3} {secs:>9.4} {gfs:>9} {ratio:>8}");
    }
    println!("sum of per-layer times: {total:.3} s");
}

/// Times each layer (consecutive dispatches of one kernel instance with the
/// same run-time shape values, e.g. one layer's channel blocks) on its own:
/// (name with its shape values, GFLOP, seconds).
fn per_layer(g: &Gpu, list: &CommandList) -> Vec<(String, f64, f64)> {
    let d = &list.dispatches;
    let mut rows = Vec::new();
    let mut i = 0;
    while i < d.len() {
        let key = d[i].kernel.key();
        let layer = |k: &ddlmvs::gpu::KernelSpec| (k.key(), k.dims.clone());
        let mut j = i;
        while j < d.len() && layer(&d[j].kernel) == layer(&d[i].kernel) {
            j += 1;
        }
        let part = CommandList {
            dispatches: d[i..j].to_vec(),
        };
        let t = Instant::now();
        g.run(&part).unwrap();
        let secs = t.elapsed().as_secs_f64();
        let gflop = 2.0 * part.total_macs() as f64 / 1e9;
        let dims = d[i].kernel.dims.iter().map(|(k, v)| format!("{k}={v}"));
        let short: String = key
            .split(';')
            .map(|kv| kv.replace("U32(", "").replace(')', ""))
            .chain(dims)
            .filter(|kv| {
                ["CIN", "NCI", "COUT", "H", "W", "K", "S"]
                    .iter()
                    .any(|p| kv.starts_with(&format!("{p}=")))
            })
            .collect::<Vec<_>>()
            .join(" ");
        rows.push((format!("{} {short}", d[i].kernel.name), gflop, secs));
        i = j;
    }
    rows
}
