//! Fusion of the 16 temple views against PatchmatchNet's own fusion
//! (reference/fusion/temple: photo 0.5, 2 consistent views, 1 px, 1 %).

mod common;

use common::clouds::share_near;

use std::time::Instant;

use ddlmvs::cli::fuse::fuse_scene;
use ddlmvs::fusion::ply::{read_ply, write_ply};
use ddlmvs::fusion::{Fuser, FusionParams};
use ddlmvs::io::scene::Scene;

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn temple_matches_patchmatchnet_fusion() {
    let (Some(refdir), Some(data)) = (common::fixture("reference/fusion/temple"), common::fixture("data/temple")) else {
        return;
    };
    let scene = Scene::open(&data).unwrap();
    let params = FusionParams {
        geo_views: 2,
        ..FusionParams::default()
    };
    let gpu = common::gpu();
    let fuser = Fuser::new(gpu.clone(), params).unwrap();
    gpu.reset_peak();
    let tmp = std::env::temp_dir().join(format!("ddlmvs_fusion_temple_{}", std::process::id()));
    let masks = tmp.join("mask");
    let t = Instant::now();
    let (cloud, summary) = fuse_scene(&fuser, &scene, &refdir, Some(&masks), false, false).unwrap();
    println!("fused {summary} (wall {:.2} s incl. I/O)", t.elapsed().as_secs_f64());
    // streaming: one reference and one source view on the device, whatever the view count
    let per_pixel = gpu.peak_bytes() as f64 / (640.0 * 480.0);
    println!(
        "peak GPU memory {:.1} MiB = {per_pixel:.1} bytes per pixel of one view (tolerance 48)",
        gpu.peak_bytes() as f64 / 1048576.0
    );
    assert!(per_pixel <= 48.0);

    // PLY round trip
    let ply = tmp.join("fused.ply");
    write_ply(&ply, &cloud).unwrap();
    assert_eq!(read_ply(&ply).unwrap(), cloud);

    let reference = read_ply(&refdir.join("fused.ply")).unwrap();
    let rel = (cloud.len() as f64 - reference.len() as f64).abs() / reference.len() as f64;
    println!(
        "points: ours {} reference {} (diff {:.4} %, tolerance 0.5 %)",
        cloud.len(),
        reference.len(),
        100.0 * rel
    );
    let (near, colour) = share_near(&cloud, &reference, 1e-5);
    println!(
        "points within 1e-5 of a reference point: {:.4} % (tolerance >= 99 %); equal colour among them {:.4} %",
        100.0 * near,
        100.0 * colour
    );

    let mut worst = 1.0f64;
    let (mut agree, mut total) = (0usize, 0usize);
    for (id, _) in scene.pairs.iter().filter(|(_, s)| !s.is_empty()) {
        let name = format!("{id:08}_final.png");
        let a = image::open(masks.join(&name)).unwrap().to_luma8();
        let b = image::open(refdir.join("mask").join(&name)).unwrap().to_luma8();
        assert_eq!(a.dimensions(), b.dimensions());
        let same = a.pixels().zip(b.pixels()).filter(|(x, y)| (x.0[0] > 127) == (y.0[0] > 127)).count();
        let n = a.pixels().len();
        worst = worst.min(same as f64 / n as f64);
        agree += same;
        total += n;
    }
    println!(
        "mask agreement: worst view {:.4} %, all views {:.4} % (tolerance >= 99.5 % per view)",
        100.0 * worst,
        100.0 * agree as f64 / total as f64
    );
    let _ = std::fs::remove_dir_all(&tmp);
    assert!(rel <= 0.005);
    assert!(near >= 0.99);
    assert!(worst >= 0.995);
}
