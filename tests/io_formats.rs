//! cam.txt, pair.txt and PFM files from the fixtures.

mod common;
use common::fixture;

use ddlmvs::io::camera::read_cam_file;
use ddlmvs::io::pair::read_pair_file;
use ddlmvs::io::pfm::{read_pfm, write_pfm};

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn temple_cams_and_pairs() {
    let Some(root) = fixture("data/temple") else {
        return;
    };
    let pairs = read_pair_file(&root.join("pair.txt")).unwrap();
    assert_eq!(pairs.len(), 16);
    assert_eq!(pairs[0], (0, vec![9, 1, 8, 13, 7, 2, 6, 3, 5, 4]));
    assert!(pairs.iter().all(|(_, s)| s.len() == 10));
    for id in 0..16 {
        let c = read_cam_file(&root.join(format!("cams/{id:08}_cam.txt"))).unwrap();
        assert!(c.depth_min > 0.4 && c.depth_max < 0.8 && c.depth_min < c.depth_max);
        assert_eq!(c.extrinsic[3], [0.0, 0.0, 0.0, 1.0]);
        // rotation part orthonormal to float precision
        for i in 0..3 {
            let n: f32 = (0..3).map(|j| c.extrinsic[i][j] * c.extrinsic[i][j]).sum();
            assert!((n - 1.0).abs() < 1e-5, "view {id} row {i}: {n}");
        }
    }
    let c0 = read_cam_file(&root.join("cams/00000000_cam.txt")).unwrap();
    println!("view 0: K = {:?}, depth {}..{}", c0.intrinsic, c0.depth_min, c0.depth_max);
    assert_eq!(c0.intrinsic[0], [1520.4, 0.0, 302.32]);
    let e = read_cam_file(&root.join("cams/no_such_cam.txt")).unwrap_err().to_string();
    assert!(e.contains("no_such_cam.txt"), "{e}");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn reference_pfm_reads_and_round_trips() {
    let Some(p) = fixture("reference/fusion/temple/depth_est/00000000.pfm") else {
        return;
    };
    let (w, h, d) = read_pfm(&p).unwrap();
    let (lo, hi) = d.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    println!("{w}x{h}, depth range {lo}..{hi}");
    assert_eq!((w, h), (640, 480));
    assert!(lo > 0.45 && hi < 0.7 && lo < 0.52 && hi > 0.62, "{lo} {hi}");
    let tmp = std::env::temp_dir().join(format!("ddlmvs_pfm_{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let out = tmp.join("rt.pfm");
    write_pfm(&out, w, h, &d).unwrap();
    // PatchmatchNet writes the same header and byte order, so the file is byte-identical.
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&p).unwrap());
    let (w2, h2, d2) = read_pfm(&out).unwrap();
    assert_eq!((w2, h2), (w, h));
    assert!(d2.iter().zip(&d).all(|(a, b)| a.to_bits() == b.to_bits()));
    let e = write_pfm(&out, w, h + 1, &d).unwrap_err().to_string();
    assert!(e.contains("rt.pfm"), "{e}");
    // Truncated copy.
    let bytes = std::fs::read(&p).unwrap();
    let cut = tmp.join("cut.pfm");
    std::fs::write(&cut, &bytes[..bytes.len() - 7]).unwrap();
    let e = read_pfm(&cut).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("cut.pfm") && e.contains("truncated"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}
