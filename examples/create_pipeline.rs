//! Times the creation of one compute pipeline from a WGSL file (for example
//! one written by `DDLMVS_DUMP_WGSL=DIR`), the phase where lavapipe turns
//! SPIR-V into optimised NIR, and of its first dispatch, where lavapipe
//! compiles it with LLVM (run with MESA_SHADER_CACHE_DISABLE=true to time a
//! cold compile). `cargo run --release --example create_pipeline -- FILE.wgsl...`
use std::time::Instant;

use ddlmvs::gpu::Gpu;

fn main() -> ddlmvs::Result<()> {
    let gpu = Gpu::new()?;
    for path in std::env::args().skip(1) {
        let source = std::fs::read_to_string(&path).map_err(|e| ddlmvs::Error::io(std::path::Path::new(&path), e))?;
        let t = Instant::now();
        let module = ddlmvs::gpu::registry::parse_and_validate(&source).map_err(ddlmvs::Error::Gpu)?;
        let naga = t.elapsed().as_secs_f64();
        let entries = ddlmvs::gpu::registry::binding_layout(&module);
        let device = &gpu.device;
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let t = Instant::now();
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: None,
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: None,
            layout: Some(&pl),
            module: &shader,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let create = t.elapsed().as_secs_f64();
        let kernel = ddlmvs::gpu::compile::Kernel {
            label: path.clone(),
            pipeline,
            layout,
            bindings: entries.len(),
        };
        let t = Instant::now();
        ddlmvs::gpu::compile::WarmBuffers::new(device).warm(device, &gpu.queue, &[&kernel])?;
        println!(
            "{path}: naga {naga:.3} s, create {create:.2} s, first dispatch {:.2} s",
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
