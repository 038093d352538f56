//! The fusion kernels against their plain-Rust twins on small synthetic scenes.

mod common;
mod fusion_support;

use ddlmvs::fusion::{DepthView, Fuser, FusionParams};

fn compare(views: &[DepthView], params: FusionParams, label: &str) {
    let gpu = Fuser::new(common::gpu(), params).unwrap();
    let cpu = Fuser::cpu(params).unwrap();
    let (mut mism, mut cmism, mut total, mut kept, mut maxd) = (0usize, 0usize, 0usize, 0usize, 0f32);
    for r in 0..views.len() {
        let srcs: Vec<&DepthView> = (0..views.len()).filter(|&j| j != r).map(|j| &views[j]).collect();
        let a = gpu.fuse_view(&views[r], &srcs).unwrap();
        let b = cpu.fuse_view(&views[r], &srcs).unwrap();
        assert_eq!(a.nonfinite_depth, b.nonfinite_depth);
        mism += a.mask.iter().zip(&b.mask).filter(|(x, y)| x != y).count();
        cmism += a.consistent.iter().zip(&b.consistent).filter(|(x, y)| x != y).count();
        total += a.mask.len();
        kept += b.points.len();
        if a.mask == b.mask {
            for (p, q) in a.points.iter().zip(&b.points) {
                for i in 0..3 {
                    maxd = maxd.max((p[i] - q[i]).abs());
                }
            }
            assert_eq!(a.colors, b.colors);
        }
    }
    println!(
        "{label}: {kept} of {total} pixels kept; mask mismatches GPU vs CPU {mism} (tolerance 0.2 %), \
         consistent-count mismatches {cmism} (tolerance 0.5 %); max |point diff| {maxd:e} (tolerance 1e-5)"
    );
    assert!(kept > total / 20, "synthetic case keeps too little to test anything");
    assert!(mism as f64 <= 0.002 * total as f64);
    assert!(cmism as f64 <= 0.005 * total as f64);
    assert!(maxd <= 1e-5);
}

#[test]
fn gpu_matches_cpu_same_size() {
    let views = fusion_support::views(7, &[(40, 32); 5], 0.012);
    compare(
        &views,
        FusionParams {
            photo: 0.3,
            geo_views: 2,
            geo_pixel: 1.0,
            geo_depth: 0.01,
        },
        "5 views 40x32",
    );
}

#[test]
fn gpu_matches_cpu_mixed_sizes_and_nan() {
    let mut views = fusion_support::views(11, &[(48, 36), (40, 30), (56, 40), (48, 36)], 0.008);
    // non-finite values in a reference and a source view
    views[0].depth[5] = f32::NAN;
    views[0].depth[100] = f32::INFINITY;
    views[0].confidence[7] = f32::NAN;
    views[2].depth[300] = f32::NAN;
    let params = FusionParams {
        photo: 0.2,
        geo_views: 1,
        geo_pixel: 0.8,
        geo_depth: 0.02,
    };
    compare(&views, params, "4 views, mixed sizes, NaN");
    let fuser = Fuser::new(common::gpu(), params).unwrap();
    let srcs: Vec<&DepthView> = views[1..].iter().collect();
    let v = fuser.fuse_view(&views[0], &srcs).unwrap();
    println!(
        "non-finite reported: depth {}, confidence {}, sources {}",
        v.nonfinite_depth, v.nonfinite_confidence, v.nonfinite_source_depth
    );
    assert_eq!((v.nonfinite_depth, v.nonfinite_confidence, v.nonfinite_source_depth), (2, 1, 1));
    assert_eq!((v.mask[5], v.mask[100], v.mask[7]), (0, 0, 0));
    assert!(v.points.iter().flatten().all(|x| x.is_finite()));
}

#[test]
fn no_sources_and_library_errors() {
    let views = fusion_support::views(3, &[(24, 16); 2], 0.0);
    let params = FusionParams {
        photo: 0.5,
        geo_views: 0,
        geo_pixel: 1.0,
        geo_depth: 0.01,
    };
    let fuser = Fuser::new(common::gpu(), params).unwrap();
    // no sources, geo_views 0: the photometric mask alone (and depth != invalid)
    let v = fuser.fuse_view(&views[0], &[]).unwrap();
    let want = views[0].confidence.iter().filter(|&&c| c > 0.5).count();
    assert_eq!(v.points.len(), want);
    let mut bad = views[1].clone();
    bad.depth.pop();
    let e = fuser.fuse_view(&views[0], &[&bad]).unwrap_err().to_string();
    println!("short depth: {e}");
    assert!(e.contains("synthetic view 1"), "{e}");
    let mut bad = views[0].clone();
    bad.colors.clear();
    let e = fuser.fuse_view(&bad, &[]).unwrap_err().to_string();
    println!("no colours: {e}");
    assert!(e.contains("synthetic view 0"), "{e}");
    assert!(
        Fuser::cpu(FusionParams {
            geo_pixel: f32::NAN,
            ..params
        })
        .is_err()
    );
}
