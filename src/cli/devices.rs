//! `ddlmvs devices`: the GPU adapters wgpu can see, and the one the engine picks.

use crate::error::Result;
use crate::gpu::Gpu;

#[derive(clap::Args, Debug)]
pub struct DevicesArgs {}

pub fn run(_: &DevicesArgs) -> Result<()> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    for a in &adapters {
        let i = a.get_info();
        println!(
            "adapter: {} ({:?}, {:?}, driver {} {})",
            i.name, i.device_type, i.backend, i.driver, i.driver_info
        );
    }
    let gpu = Gpu::new()?;
    println!("engine uses: {}", gpu.adapter_name);
    let fma = match crate::gpu::probe::fma_rounding(&gpu)? {
        crate::gpu::probe::FmaRounding::Fused => "fused (one rounding, as PyTorch's CPU kernels)",
        crate::gpu::probe::FmaRounding::Unfused => "not fused (multiply and add rounded apart: results cannot match PyTorch bit for bit)",
    };
    println!("fma: {fma}");
    Ok(())
}
