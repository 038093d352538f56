//! A 1600x1200 view with 4 source views is recorded (not run) and every
//! buffer a kernel binds stays within WebGPU's default 128 MiB per storage
//! binding: warping, correlation and aggregation are fused, so no warped
//! feature volume exists.

mod common;

use common::{fixture, gpu};
use ddlmvs::gpu::CommandList;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::featurenet::FeatureMaps;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{NetworkConfig, PatchmatchNet};

#[test]
fn dtu_sized_view_fits_default_binding_limit() {
    let (Some(w), Some(scene)) = (fixture("weights/patchmatchnet/params_000007.ckpt"), fixture("data/temple")) else { return };
    let g = gpu();
    let net = PatchmatchNet::load(&ddlmvs::model::Weights::load(&w).unwrap(), &g).unwrap();
    let scene = Scene::open(&scene).unwrap();
    let (h, wd) = (1200usize, 1600usize);
    let view = |id: u32| {
        let cam = scene.view(id).unwrap().camera.scaled(2.5, 2.5);
        PreparedView {
            image: g.tensor(&[3, h, wd]),
            features: FeatureMaps {
                levels: [g.tensor(&[h / 2, wd / 2, 16]), g.tensor(&[h / 4, wd / 4, 32]), g.tensor(&[h / 8, wd / 8, 64])],
                height: h,
                width: wd,
            },
            camera: cam,
        }
    };
    let views: Vec<PreparedView> = [0u32, 9, 1, 8, 13].iter().map(|&i| view(i)).collect();
    let srcs: Vec<&PreparedView> = views[1..].iter().collect();
    let mut list = CommandList::new();
    net.feature.record(&g, &mut list, &views[0].image);
    net.record_view(&g, &mut list, &views[0], &srcs, &NetworkConfig::default(), None).unwrap();
    let limit = wgpu::Limits::default().max_storage_buffer_binding_size as u64;
    let max = list.max_binding_bytes();
    println!(
        "1600x1200, 4 sources: largest binding {:.1} MiB (limit {:.0} MiB); buffers touched by one view {:.1} MiB; {} dispatches, {:.1} GMAC",
        max as f64 / 1048576.0,
        limit as f64 / 1048576.0,
        list.distinct_bytes() as f64 / 1048576.0,
        list.dispatches.len(),
        list.total_macs() as f64 / 1e9
    );
    assert!(max <= limit, "a binding of {max} bytes exceeds the {limit}-byte default limit");
}
