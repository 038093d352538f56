//! Microbenchmark: what one device memory load costs, by access pattern.
//! PatchmatchNet's warping reads about 0.94 billion source-feature values per
//! 640x480 view (4 bilinear taps x channels x hypotheses x source views), so
//! the cost of a load bounds the warping time from below.
//! Run: `cargo bench --bench device_loads`.

use std::time::Instant;

use ddlmvs::gpu::Gpu;
use wgpu::util::DeviceExt;

/// Invocations per dispatch and loads per invocation.
const INVOCATIONS: u32 = 1 << 20;
const LOADS: u32 = 32;
/// Elements in the source buffer (8 MiB: larger than L2, smaller than L3).
const ELEMENTS: u32 = 1 << 21;

struct Case {
    name: &'static str,
    /// WGSL declaration of binding 0.
    decl: &'static str,
    /// Loop body adding one load at element index `e` (vec4 index for vec4 cases) into `s`.
    body: &'static str,
    /// Position of load k of invocation id.
    position: &'static str,
    /// f32 values per load.
    width: u32,
}

const CASES: &[Case] = &[
    Case {
        name: "f32, lanes read neighbours",
        decl: "var<storage, read> src: array<f32>;",
        body: "s += vec4<f32>(src[e]);",
        position: "(id + k * 4099u) % ELEMENTS",
        width: 1,
    },
    Case {
        name: "f32, scattered",
        decl: "var<storage, read> src: array<f32>;",
        body: "s += vec4<f32>(src[e]);",
        position: "(id * 2654435761u + k * 40503u) % ELEMENTS",
        width: 1,
    },
    Case {
        name: "f32, same for all lanes",
        decl: "var<storage, read> src: array<f32>;",
        body: "s += vec4<f32>(src[e]);",
        position: "((id / 64u) * 64u + k * 4099u) % ELEMENTS",
        width: 1,
    },
    Case {
        name: "vec4, scattered",
        decl: "var<storage, read> src: array<vec4<f32>>;",
        body: "s += src[e];",
        position: "(id * 2654435761u + k * 40503u) % (ELEMENTS / 4u)",
        width: 4,
    },
    Case {
        name: "rgba32float texel, scattered",
        decl: "var src: texture_2d<f32>;",
        body: "s += textureLoad(src, vec2<u32>(e % 1024u, e / 1024u), 0);",
        position: "(id * 2654435761u + k * 40503u) % (ELEMENTS / 4u)",
        width: 4,
    },
];

fn main() {
    let gpu = Gpu::new().expect("no GPU adapter");
    let d = &gpu.device;
    println!("device: {}", gpu.adapter_name);
    let data: Vec<f32> = (0..ELEMENTS).map(|i| (i % 97) as f32).collect();
    let buffer = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("loads.src"),
        contents: bytemuck::cast_slice(&data),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let texture = d.create_texture_with_data(
        &gpu.queue,
        &wgpu::TextureDescriptor {
            label: Some("loads.texture"),
            size: wgpu::Extent3d {
                width: 1024,
                height: ELEMENTS / 4 / 1024,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        },
        Default::default(),
        bytemuck::cast_slice(&data),
    );
    let texture_view = texture.create_view(&Default::default());
    let out = d.create_buffer(&wgpu::BufferDescriptor {
        label: Some("loads.out"),
        size: INVOCATIONS as u64 * 16,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    });
    println!("{:<30} {:>10} {:>16} {:>14}", "pattern", "seconds", "ns per load", "ns per f32");
    for case in CASES {
        let code = format!(
            "const ELEMENTS: u32 = {ELEMENTS}u;\n\
             @group(0) @binding(0) {decl}\n\
             @group(0) @binding(1) var<storage, read_write> dst: array<vec4<f32>>;\n\
             @compute @workgroup_size(64)\n\
             fn main(@builtin(global_invocation_id) gid: vec3<u32>) {{\n\
                 let id = gid.x + gid.y * 65536u;\n\
                 var s = vec4<f32>(0.0);\n\
                 for (var k = 0u; k < {LOADS}u; k++) {{ let e = {position}; {body} }}\n\
                 dst[id] = s;\n\
             }}",
            decl = case.decl,
            position = case.position,
            body = case.body
        );
        let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(case.name),
            source: wgpu::ShaderSource::Wgsl(code.into()),
        });
        let pipeline = d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(case.name),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let source = if case.decl.contains("texture") {
            wgpu::BindingResource::TextureView(&texture_view)
        } else {
            buffer.as_entire_binding()
        };
        let bind_group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: source,
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: out.as_entire_binding(),
                },
            ],
        });
        // one warm-up, then the fastest of five
        let mut best = f64::INFINITY;
        for rep in 0..6 {
            let mut encoder = d.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, &bind_group, &[]);
                pass.dispatch_workgroups(1024, INVOCATIONS / 64 / 1024, 1);
            }
            let t = Instant::now();
            gpu.queue.submit([encoder.finish()]);
            d.poll(wgpu::PollType::wait_indefinitely()).expect("poll");
            if rep > 0 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        let loads = INVOCATIONS as f64 * LOADS as f64;
        println!(
            "{:<30} {:>10.4} {:>16.2} {:>14.2}",
            case.name,
            best,
            best * 1e9 / loads,
            best * 1e9 / loads / case.width as f64
        );
    }
}
