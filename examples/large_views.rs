//! Which tensors of one view exceed a storage binding, stage by stage, at large sizes
//! (issue 21). Records FeatureNet and a view with 2 sources at each size, both heads,
//! on scratch tensors (nothing runs; a buffer over the limit is a 16-byte stand-in whose
//! size the device context reports), and prints per stage its largest binding that fits
//! and the largest that does not.
//!
//! `cargo run --release --example large_views [-- 1600x1200 4000x3000 ...]`
//! (default: 1, 3, 12 and 24 MP). FeatureNet and the refinement are planned as `infer`
//! plans them (tiled where the whole image does not fit), each window reported apart.
//! The PatchMatch stages are recorded for the whole view: what one pass would need. `infer`
//! runs a view whose tensors pass the limit in windows instead (src/engine/tiled.rs).

use ddlmvs::error::Error;
use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::io::camera::Camera;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{HeadKind, NetworkConfig, PatchmatchNet, Weights};

fn camera(h: usize, w: usize, x: f32) -> Camera {
    Camera {
        extrinsic: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        intrinsic: [[w as f32, 0.0, w as f32 / 2.0], [0.0, w as f32, h as f32 / 2.0], [0.0, 0.0, 1.0]],
        depth_min: 1.0,
        depth_max: 4.0,
    }
}

/// One flushed part of the recording: its labels, its largest binding that fits, and
/// the largest buffer over the limit asked for while it was recorded.
fn report(gpu: &Gpu, list: &CommandList, what: &str) {
    let mut labels: Vec<&str> = list.dispatches.iter().map(|d| d.label).collect();
    labels.dedup();
    labels.truncate(4);
    let over = match gpu.check_errors() {
        Err(Error::DeviceLimit { needed, .. }) => format!("OVER: {} MiB", needed >> 20),
        Err(e) => format!("error: {e}"),
        Ok(()) => "fits".into(),
    };
    println!(
        "    {what:<12} largest binding {:>6.1} MiB, {over:<14} ({})",
        list.max_binding_bytes() as f64 / 1048576.0,
        labels.join(", ")
    );
}

fn record(gpu: &Gpu, net: &PatchmatchNet, (h, w): (usize, usize)) -> ddlmvs::Result<()> {
    // what an earlier size left unreported
    let _ = gpu.check_errors();
    let mut list = CommandList::new();
    let cfg = NetworkConfig {
        propagate_stage3_first: net.head_kind() == HeadKind::PatchmatchNet,
        ..NetworkConfig::default()
    };
    let fnet = |l: &CommandList| {
        report(gpu, l, "FeatureNet");
        Ok(())
    };
    let mut views = Vec::new();
    for x in [0.0, 0.1, -0.1] {
        let image = gpu.tensor(&[3, h, w]);
        let features = match net.record_features(gpu, &mut list, &image, &cfg.tiling, Some(&fnet)) {
            Ok(f) => f,
            Err(e) => {
                println!("    FeatureNet   refused: {e}");
                return Ok(());
            }
        };
        if !list.is_empty() {
            report(gpu, &list, "FeatureNet");
            list.dispatches.clear();
        }
        views.push(PreparedView {
            image,
            features,
            camera: camera(h, w, x),
        });
    }
    let srcs: Vec<&PreparedView> = views[1..].iter().collect();
    let part = std::cell::Cell::new(0usize);
    let names = ["stage 3", "stage 2", "stage 1"];
    let flush = |l: &CommandList| {
        let i = part.get();
        part.set(i + 1);
        report(gpu, l, names.get(i).copied().unwrap_or("refine tile"));
        Ok(())
    };
    match net.record_view(gpu, &mut list, &views[0], &srcs, &cfg, Some(&flush)) {
        Ok(_) => report(gpu, &list, "refinement"),
        Err(e) => println!("    refinement   refused: {e}"),
    }
    Ok(())
}

fn main() -> ddlmvs::Result<()> {
    let sizes: Vec<(usize, usize)> = std::env::args()
        .skip(1)
        .filter_map(|a| a.split_once('x').and_then(|(w, h)| Some((h.parse().ok()?, w.parse().ok()?))))
        .collect();
    let sizes = if sizes.is_empty() {
        vec![(864, 1152), (1504, 2000), (3000, 4000), (4000, 6000)]
    } else {
        sizes
    };
    let gpu = Gpu::new()?;
    println!(
        "binding limit {} MiB; memory budget {} MiB",
        gpu.max_binding_bytes() >> 20,
        gpu.default_memory_budget() >> 20
    );
    for head in [HeadKind::PatchmatchNet, HeadKind::Ddl] {
        let w = match head {
            HeadKind::Ddl => Weights::bundled_ddl()?,
            HeadKind::PatchmatchNet => Weights::bundled_patchmatchnet()?,
        };
        let net = PatchmatchNet::load_with_head(&w, &gpu, Some(head))?;
        for &(h, wd) in &sizes {
            println!("{} head, {wd}x{h} ({:.1} MP), 2 sources:", head.name(), (h * wd) as f64 / 1e6);
            record(&gpu, &net, (h / 8 * 8, wd / 8 * 8))?;
        }
    }
    Ok(())
}
