//! Render time per view of the synthetic-scene kernel (GPU) and of its CPU twin.
//! `cargo bench --bench synth [-- WIDTHxHEIGHT]` (default 640x480 and 320x240).

use std::time::Instant;

use ddlmvs::gpu::Gpu;
use ddlmvs::synth::cpu::render_view_cpu;
use ddlmvs::synth::{render_view, world};

fn main() {
    let gpu = Gpu::new().expect("no GPU adapter");
    println!("device: {}", gpu.adapter_name);
    let sizes: Vec<(usize, usize)> = match std::env::args().skip(1).find(|a| a.contains('x')) {
        Some(s) => {
            let (w, h) = s.split_once('x').unwrap();
            vec![(w.parse().unwrap(), h.parse().unwrap())]
        }
        None => vec![(320, 240), (640, 480)],
    };
    let desc = world::generate(1);
    for (w, h) in sizes {
        let rig = world::cameras(&desc, 8, w, h, false, 1);
        render_view(&gpu, &desc, &rig[0], w, h).unwrap(); // compile the pipeline
        let reps = 3;
        let t = Instant::now();
        for _ in 0..reps {
            for cam in &rig {
                render_view(&gpu, &desc, cam, w, h).unwrap();
            }
        }
        let gpu_ms = 1000.0 * t.elapsed().as_secs_f64() / (reps * rig.len()) as f64;
        let t = Instant::now();
        render_view_cpu(&desc, &rig[0], w, h);
        let cpu_ms = 1000.0 * t.elapsed().as_secs_f64();
        println!(
            "{w}x{h}, {} primitives: GPU {gpu_ms:.1} ms per view (incl. upload and readback, mean of {} views), CPU twin (1 thread) {cpu_ms:.1} ms per view",
            desc.primitives.len(),
            reps * rig.len()
        );
    }
}
