//! Comparing point clouds.

use std::collections::HashMap;

use ddlmvs::fusion::PointCloud;

/// Share of `ours` within `tol` of some point of `reference`, and of those the share with equal colours.
pub fn share_near(ours: &PointCloud, reference: &PointCloud, tol: f32) -> (f64, f64) {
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
