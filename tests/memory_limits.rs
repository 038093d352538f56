//! Views at DTU (1600x1200) and Tanks (2048x1536) sizes with 4 source views
//! are recorded (not run), and every buffer a kernel binds stays within
//! WebGPU's default 128 MiB per storage binding: warping, correlation and
//! aggregation are fused, so no warped feature volume exists, and the large
//! channel concatenations stay two buffers.

mod common;

use common::{fixture, gpu};
use ddlmvs::gpu::CommandList;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::featurenet::FeatureMaps;
use ddlmvs::model::network::HeadKind;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{NetworkConfig, PatchmatchNet};

/// Records one view at `(h, w)` with the given weights and returns the
/// largest binding in bytes.
fn largest_binding(weights: &str, h: usize, wd: usize, label: &str) -> Option<u64> {
    let (Some(w), Some(scene)) = (fixture(weights), fixture("data/temple")) else {
        return None;
    };
    let g = gpu();
    let net = PatchmatchNet::load_with_head(&ddlmvs::model::Weights::load(&w).unwrap(), &g, None).unwrap();
    let scene = Scene::open(&scene).unwrap();
    let s = wd as f32 / 640.0;
    let view = |id: u32| {
        let cam = scene.view(id).unwrap().camera.scaled(s, h as f32 / 480.0);
        PreparedView {
            image: g.tensor(&[3, h, wd]),
            features: FeatureMaps {
                levels: [
                    g.tensor(&[h / 2, wd / 2, 16]),
                    g.tensor(&[h / 4, wd / 4, 32]),
                    g.tensor(&[h / 8, wd / 8, 64]),
                ],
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
    let cfg = NetworkConfig {
        propagate_stage3_first: net.head_kind() == HeadKind::PatchmatchNet,
        ..NetworkConfig::default()
    };
    net.record_view(&g, &mut list, &views[0], &srcs, &cfg, None).unwrap();
    let limit = wgpu::Limits::default().max_storage_buffer_binding_size;
    let max = list.max_binding_bytes();
    let worst = list
        .dispatches
        .iter()
        .find(|d| d.bindings.iter().any(|b| b.buffer.size == max))
        .map(|d| d.kernel.name)
        .unwrap_or("-");
    println!(
        "{label} {wd}x{h}, 4 sources: largest binding {:.1} MiB (in {worst}; limit {:.0} MiB); buffers touched by one view {:.1} MiB; {} dispatches, {:.1} GMAC",
        max as f64 / 1048576.0,
        limit as f64 / 1048576.0,
        list.distinct_bytes() as f64 / 1048576.0,
        list.dispatches.len(),
        list.total_macs() as f64 / 1e9
    );
    Some(max)
}

const LIMIT: u64 = 128 << 20;

/// [`largest_binding`] (a skip when the weights are missing), within [`LIMIT`].
fn assert_fits_default_limit(weights: &str, h: usize, w: usize, label: &str) {
    let Some(max) = largest_binding(weights, h, w, label) else {
        return;
    };
    assert!(max <= LIMIT, "a binding of {max} bytes exceeds the default limit");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn dtu_sized_view_fits_default_binding_limit() {
    assert_fits_default_limit("weights/patchmatchnet/params_000007.ckpt", 1200, 1600, "PatchmatchNet");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn tanks_sized_view_fits_default_binding_limit() {
    // PatchmatchNet's Tanks and Temples setting: max_dim 2048
    assert_fits_default_limit("weights/patchmatchnet/params_000007.ckpt", 1536, 2048, "PatchmatchNet");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn ddl_head_at_dtu_size_fits_default_binding_limit() {
    assert_fits_default_limit("reference/ddl/ddlmvs_seed23.ckpt", 1200, 1600, "DDL-MVS");
}
