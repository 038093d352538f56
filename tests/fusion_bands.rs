//! Fusion of a reference in bands of rows (what a view over the binding limit gets, e.g.
//! 24 MP) against the same reference fused at once, on the temple's reference depth maps.

mod common;

use common::clouds::share_near;

use ddlmvs::fusion::{Fuser, FusionParams, PointCloud};
use ddlmvs::io::scene::Scene;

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
