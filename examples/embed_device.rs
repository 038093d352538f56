//! Embedding ddlmvs in a host application that owns its wgpu device (a
//! renderer, say): the host renders a synthetic scene on *its* device, hands
//! the images and cameras to the engine from memory, and gets depth maps back.
//!
//! cargo run --release --example embed_device [-- WEIGHTS]   (default: the bundled PatchmatchNet weights)

use std::sync::Arc;

use ddlmvs::HostTensor;
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::gpu::Gpu;
use ddlmvs::synth::{SynthParams, render_scene};

fn main() -> ddlmvs::Result<()> {
    let weights_path = std::env::args().nth(1).map(std::path::PathBuf::from);

    // The host's own device and queue (WebGPU default limits are enough).
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
        .map_err(|e| ddlmvs::Error::Gpu(format!("no adapter: {e}")))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default()))
        .map_err(|e| ddlmvs::Error::Gpu(format!("no device: {e}")))?;

    // The engine shares that device: wrap it once, use it for rendering and inference.
    let gpu: Arc<Gpu> = Gpu::from_device(device, queue, adapter.get_info().name);
    let scene = render_scene(
        &gpu,
        &SynthParams {
            seed: 3,
            views: 3,
            width: 160,
            height: 120,
            lighting_changes: false,
            ..Default::default()
        },
    )?;

    let weights = ddlmvs::model::Weights::load_or_bundled(weights_path.as_deref())?;
    let engine = Engine::with_gpu(gpu.clone(), &weights, EngineConfig::default())?;

    // Images from memory: [3, H, W] floats in [0, 1].
    let inputs: Vec<ImageInput> = scene
        .images
        .iter()
        .zip(&scene.cameras)
        .map(|(rgb, cam)| {
            let (w, h) = (scene.params.width, scene.params.height);
            let mut chw = vec![0f32; 3 * w * h];
            for (i, px) in rgb.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    chw[c * w * h + i] = px[c] as f32 / 255.0;
                }
            }
            ImageInput {
                image: HostTensor::new(vec![3, h, w], chw),
                camera: *cam,
            }
        })
        .collect();
    let result = engine.infer(&inputs[1], &[inputs[0].clone(), inputs[2].clone()])?;

    // Compare with the renderer's exact depth.
    let gt = &scene.depths[1];
    let (mut sum, mut n) = (0f64, 0usize);
    for (d, g) in result.depth.data.iter().zip(gt) {
        if *g > 0.0 {
            sum += (d - g).abs() as f64;
            n += 1;
        }
    }
    println!(
        "view 1: {}x{} depth map, mean |error| {:.3} (scene units) over {n} pixels, peak GPU memory {:.1} MiB",
        result.depth.shape[1],
        result.depth.shape[0],
        sum / n.max(1) as f64,
        result.peak_gpu_bytes as f64 / 1048576.0
    );
    Ok(())
}
