//! Fusion of a reference in bands of rows (what a view over the binding limit gets, e.g.
//! 24 MP) against the same reference fused at once, on the temple's reference depth maps.

mod common;

use std::collections::HashMap;

use ddlmvs::fusion::{Fuser, FusionParams, PointCloud};
use ddlmvs::io::scene::Scene;

/// Share of `ours` within `tol` of some point of `reference`, and of those the share with equal colours.
fn share_near(ours: &PointCloud, reference: &PointCloud, tol: f32) -> (f64, f64) {
    let key = |p: &[f32; 3]| p.map(|v| (v / tol).floor() as i64);
    let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    for (i, p) in reference.points.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i as u32);
    }
    let (mut near, mut same_colour) = (0usize, 0usize);
    for (p, c) in ours.points.iter().zip(&ours.colors) {
        let k = key(p);
        let mut best: Option<(f32, u32)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &i in v {
                            let q = reference.points[i as usize];
                            let d2: f32 = (0..3).map(|a| (p[a] - q[a]).powi(2)).sum();
                            if best.is_none_or(|b| d2 < b.0) {
                                best = Some((d2, i));
                            }
                        }
                    }
                }
            }
        }
        if let Some((d2, i)) = best
            && d2.sqrt() <= tol
        {
            near += 1;
            same_colour += (reference.colors[i as usize] == *c) as usize;
        }
    }
    (near as f64 / ours.len().max(1) as f64, same_colour as f64 / near.max(1) as f64)
}

/// A reference fused in bands of rows (what a view over the binding limit gets, e.g. 24 MP)
/// gives the same cloud as fused at once, up to the rounding of matrices composed for a
/// moved principal point: masks equal on >= 99.99 % of pixels and >= 99.9 % of the banded
/// points within 1e-5 of a whole-view point (temple views 0 and 7, bands of 100 rows, the
/// last one short; measured 99.9987 % and 99.96 % on view 0).
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn banded_fusion_matches_the_whole_reference() {
    use ddlmvs::fusion::DepthView;
    use ddlmvs::fusion::load::DepthDir;
    let (Some(refdir), Some(data)) = (common::fixture("reference/fusion/temple"), common::fixture("data/temple")) else {
        return;
    };
    let scene = Scene::open(&data).unwrap();
    let gpu = common::gpu();
    let whole = Fuser::new(gpu.clone(), FusionParams::default()).unwrap();
    let mut banded = Fuser::new(gpu, FusionParams::default()).unwrap();
    banded.band_rows = Some(100);
    let mut dir = DepthDir::new(&scene, &refdir);
    for id in [0u32, 7] {
        let reference = dir.reference(id).unwrap();
        let held: Vec<_> = scene.sources_of(id).unwrap().iter().map(|&s| dir.source(s).unwrap()).collect();
        let sources: Vec<&DepthView> = held.iter().map(|v| &**v).collect();
        let a = whole.fuse_view(&reference, &sources).unwrap();
        let b = banded.fuse_view(&reference, &sources).unwrap();
        let same = a.mask.iter().zip(&b.mask).filter(|(x, y)| x == y).count() as f64 / a.mask.len() as f64;
        let (near, _) = share_near(
            &PointCloud {
                points: b.points.clone(),
                colors: b.colors.clone(),
            },
            &PointCloud {
                points: a.points.clone(),
                colors: a.colors.clone(),
            },
            1e-5,
        );
        println!(
            "view {id}: {} points whole, {} in bands of 100 rows; masks equal on {:.4} % (tolerance 99.99 %), banded points within 1e-5 of whole ones {:.4} % (tolerance 99.9 %); kept {} / {}",
            a.points.len(),
            b.points.len(),
            100.0 * same,
            100.0 * near,
            a.stats.kept,
            b.stats.kept
        );
        assert!(same >= 0.9999 && near >= 0.999);
        assert_eq!((b.mask.len(), b.stats.pixels), (a.mask.len(), a.stats.pixels));
        assert_eq!(b.stats.kept, b.points.len());
    }
}
