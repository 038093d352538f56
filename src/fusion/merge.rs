//! Fusion that merges each chain of consistent pixels into one point (`fuse --merge`), the
//! way COLMAP's `stereo_fusion` defines a point, beside PatchmatchNet's fusion ([`super::Fuser`])
//! that writes one point per confirmed reference pixel (so a surface seen by n views appears
//! about n times).
//!
//! The views are visited in order, their pixels row by row. An unused pixel with a depth
//! seeds a point; its 3-D position is projected into every overlapping view not yet visited
//! as a seed view, and the pixel it lands on (rounded) joins when it is unused, its depth is
//! within `geo_depth` (relative) of the seed's projected depth, the seed projects within
//! `geo_pixel` of it and, with normals, its normal is within `max_normal_deg` of the seed's.
//! Each joined pixel is projected onward in turn (depth-first, up to `max_traversal` steps
//! from the seed and `max_pixels` pixels), always checked against the seed. Every pixel
//! reached is used up, and a chain of at least `min_pixels` pixels becomes one point at
//! the per-axis median of its pixels' positions (colour and normal likewise). All on the
//! host, deterministic: the same maps give the same points in the same order.

use super::matrices::CameraF64;
use super::{FilterStats, PointCloud};

/// Thresholds of [`merge_views`]. The defaults are COLMAP's `StereoFusionOptions` defaults
/// (normal check off: it needs normals).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MergeParams {
    /// Pixels a chain needs to become a point (seed included).
    pub min_pixels: usize,
    /// Reprojection error of the seed in a joining pixel's view, in pixels (inclusive).
    pub geo_pixel: f32,
    /// Relative depth error of the seed's projection against a joining pixel (inclusive).
    pub geo_depth: f32,
    /// Largest angle between a joining pixel's normal and the seed's, in degrees.
    pub max_normal_deg: Option<f32>,
    /// Steps from the seed along which pixels are followed.
    pub max_traversal: usize,
    /// Pixels after which a chain stops growing.
    pub max_pixels: usize,
}

impl Default for MergeParams {
    fn default() -> Self {
        MergeParams {
            min_pixels: 5,
            geo_pixel: 2.0,
            geo_depth: 0.01,
            max_normal_deg: None,
            max_traversal: 100,
            max_pixels: 10_000,
        }
    }
}

/// One view as [`merge_views`] reads it.
pub struct MergeView {
    pub camera: CameraF64,
    pub width: usize,
    pub height: usize,
    /// Row-major; 0 (or anything not finite and positive) where the pixel has no usable depth.
    pub depth: Vec<f32>,
    /// RGB per pixel.
    pub colors: Vec<u8>,
    /// World-space unit normals per pixel, if there are any.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Indices (into the slice given to [`merge_views`]) of the views that overlap this one.
    pub overlap: Vec<usize>,
}

impl MergeView {
    fn depth_at(&self, p: usize) -> Option<f64> {
        let d = self.depth[p] as f64;
        (d.is_finite() && d > 0.0).then_some(d)
    }

    /// `(column, row, depth)` of world point `x` in this view.
    fn project(&self, x: [f64; 3]) -> [f64; 3] {
        let (e, k) = (&self.camera.e, &self.camera.k);
        let c = [0, 1, 2].map(|i| e[i][0] * x[0] + e[i][1] * x[1] + e[i][2] * x[2] + e[i][3]);
        let q = [0, 1, 2].map(|i| k[i][0] * c[0] + k[i][1] * c[1] + k[i][2] * c[2]);
        [q[0] / q[2], q[1] / q[2], c[2]]
    }

    fn back_project(&self, p: usize, d: f64) -> [f64; 3] {
        let (ki, ei) = (&self.camera.k_inv, &self.camera.e_inv);
        let q = [(p % self.width) as f64, (p / self.width) as f64, 1.0];
        let c = [0, 1, 2].map(|i| d * (ki[i][0] * q[0] + ki[i][1] * q[1] + ki[i][2] * q[2]));
        [0, 1, 2].map(|i| ei[i][0] * c[0] + ei[i][1] * c[1] + ei[i][2] * c[2] + ei[i][3])
    }
}

/// The merged cloud, with a normal per point when the views had normals.
#[derive(Debug, Default)]
pub struct Merged {
    pub cloud: PointCloud,
    pub normals: Option<Vec<[f32; 3]>>,
    /// Per view: 255 where the pixel went into a point.
    pub masks: Vec<Vec<u8>>,
    /// Pixels in chains too short to become a point, per view.
    pub short_chains: Vec<usize>,
}

/// A merged point: position, colour and (with normals) its unit normal.
type Point = ([f32; 3], [u8; 3], Option<[f32; 3]>);

/// The pixels of one chain, gathered for the medians.
#[derive(Default)]
struct Chain {
    pixels: Vec<(usize, usize)>,
    xyz: [Vec<f32>; 3],
    rgb: [Vec<f32>; 3],
    normal: [Vec<f32>; 3],
}

impl Chain {
    fn clear(&mut self) {
        self.pixels.clear();
        for v in self.xyz.iter_mut().chain(&mut self.rgb).chain(&mut self.normal) {
            v.clear();
        }
    }
}

/// The median as COLMAP takes it: the middle value, or the mean of the two middle ones.
fn median(v: &mut [f32]) -> f32 {
    let n = v.len();
    let (_, &mut hi, _) = v.select_nth_unstable_by(n / 2, f32::total_cmp);
    if n % 2 == 1 {
        return hi;
    }
    let lo = v[..n / 2].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    0.5 * (lo + hi)
}

struct Merger<'a> {
    views: &'a [MergeView],
    params: MergeParams,
    min_cos: f64,
    used: Vec<Vec<bool>>,
    seeded: Vec<bool>,
    chain: Chain,
    stack: Vec<(usize, usize, usize)>,
}

impl Merger<'_> {
    /// Follows the chain seeded at pixel `p` of view `v` into `self.chain`.
    fn follow(&mut self, v: usize, p: usize) {
        self.chain.clear();
        self.stack.clear();
        self.stack.push((v, p, 0));
        let (mut seed, mut seed_n) = ([0f64; 3], [0f64; 3]);
        while let Some((i, q, level)) = self.stack.pop() {
            let view = &self.views[i];
            if self.used[i][q] {
                continue;
            }
            let Some(d) = view.depth_at(q) else { continue };
            if level > 0 {
                let [u, r, z] = view.project(seed);
                let (du, dr) = (u - (q % view.width) as f64, r - (q / view.width) as f64);
                let geo = self.params.geo_pixel as f64;
                if !((z - d).abs() <= self.params.geo_depth as f64 * d && du * du + dr * dr <= geo * geo) {
                    continue;
                }
            }
            let n = view.normals.as_ref().map(|n| n[q].map(f64::from));
            if let (Some(n), true) = (n, level > 0 && self.params.max_normal_deg.is_some())
                && n[0] * seed_n[0] + n[1] * seed_n[1] + n[2] * seed_n[2] < self.min_cos
            {
                continue;
            }
            let x = view.back_project(q, d);
            self.used[i][q] = true;
            self.chain.pixels.push((i, q));
            for a in 0..3 {
                self.chain.xyz[a].push(x[a] as f32);
                self.chain.rgb[a].push(view.colors.get(3 * q + a).copied().unwrap_or(0) as f32);
                if let Some(n) = n {
                    self.chain.normal[a].push(n[a] as f32);
                }
            }
            if level == 0 {
                (seed, seed_n) = (x, n.unwrap_or([0.0; 3]));
            }
            if self.chain.pixels.len() >= self.params.max_pixels {
                break;
            }
            if level + 1 >= self.params.max_traversal {
                continue;
            }
            for &j in &view.overlap {
                let other = &self.views[j];
                if self.seeded[j] {
                    continue;
                }
                let [u, r, z] = other.project(x);
                let (u, r) = (u.round(), r.round());
                if z > 0.0 && u >= 0.0 && r >= 0.0 && u < other.width as f64 && r < other.height as f64 {
                    self.stack.push((j, r as usize * other.width + u as usize, level + 1));
                }
            }
        }
    }

    /// The chain's point (position, colour, normal), if it is long enough.
    fn point(&mut self) -> Option<Point> {
        if self.chain.pixels.len() < self.params.min_pixels {
            return None;
        }
        let c = &mut self.chain;
        let xyz = [0, 1, 2].map(|a| median(&mut c.xyz[a]));
        let rgb = [0, 1, 2].map(|a| median(&mut c.rgb[a]).round().clamp(0.0, 255.0) as u8);
        let normal = (!c.normal[0].is_empty()).then(|| [0, 1, 2].map(|a| median(&mut c.normal[a])));
        let normal = match normal {
            Some(n) => {
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len.is_nan() || len <= f32::EPSILON {
                    return None;
                }
                Some(n.map(|v| v / len))
            }
            None => None,
        };
        Some((xyz, rgb, normal))
    }
}

/// Merges the views' depth maps into one cloud (see the module docs); `on_view(i)` is
/// called after view `i` has been the seed view.
pub fn merge_views(views: &[MergeView], params: &MergeParams, mut on_view: impl FnMut(usize)) -> Merged {
    let with_normals = views.iter().all(|v| v.normals.is_some()) && !views.is_empty();
    let mut m = Merger {
        views,
        params: *params,
        min_cos: params.max_normal_deg.map_or(-2.0, |d| (d as f64).to_radians().cos()),
        used: views.iter().map(|v| vec![false; v.depth.len()]).collect(),
        seeded: vec![false; views.len()],
        chain: Chain::default(),
        stack: Vec::new(),
    };
    let mut out = Merged {
        normals: with_normals.then(Vec::new),
        masks: views.iter().map(|v| vec![0u8; v.depth.len()]).collect(),
        short_chains: vec![0; views.len()],
        ..Default::default()
    };
    for (i, v) in views.iter().enumerate() {
        for p in 0..v.depth.len() {
            if m.used[i][p] || v.depth_at(p).is_none() {
                continue;
            }
            m.follow(i, p);
            match m.point() {
                Some((xyz, rgb, normal)) => {
                    out.cloud.points.push(xyz);
                    out.cloud.colors.push(rgb);
                    if let (Some(all), Some(n)) = (out.normals.as_mut(), normal) {
                        all.push(n);
                    }
                    for &(j, q) in &m.chain.pixels {
                        out.masks[j][q] = 255;
                    }
                }
                None => {
                    for &(j, _) in &m.chain.pixels {
                        out.short_chains[j] += 1;
                    }
                }
            }
        }
        m.seeded[i] = true;
        on_view(i);
    }
    out
}

/// Where a view's pixels went in a merged fusion, as [`FilterStats`]: no depth, confidence at
/// or below the threshold (both counted by the caller before it zeroed those depths), in no
/// point (a chain too short; shown as the geometric filter) and kept.
pub fn merge_stats(pixels: usize, no_depth: usize, low_confidence: usize, mask: &[u8]) -> FilterStats {
    let kept = mask.iter().filter(|&&m| m != 0).count();
    FilterStats {
        pixels,
        no_depth,
        low_confidence,
        inconsistent: pixels - no_depth - low_confidence - kept,
        kept,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(tx: f32, depth: f32, overlap: Vec<usize>) -> MergeView {
        let (w, h) = (32, 24);
        MergeView {
            camera: crate::fusion::matrices::shifted_camera(tx, 50.0, 16.0, 12.0),
            width: w,
            height: h,
            depth: vec![depth; w * h],
            colors: vec![100; 3 * w * h],
            normals: Some(vec![[0.0, 0.0, -1.0]; w * h]),
            overlap,
        }
    }

    #[test]
    fn a_plane_seen_by_five_views_merges_into_chains_of_five_or_more() {
        // five cameras shifted along x see the fronto-parallel plane z = 4
        let views: Vec<MergeView> = (0..5)
            .map(|i| view(-0.1 * i as f32, 4.0, (0..5).filter(|&j| j != i).collect()))
            .collect();
        let out = merge_views(&views, &MergeParams::default(), |_| {});
        let seen_by_all: Vec<usize> = (0..32 * 24)
            .filter(|&p| {
                views.iter().all(|v| {
                    let [u, r, z] = v.project(views[0].back_project(p, 4.0));
                    z > 0.0 && u.round() >= 0.0 && u.round() < 32.0 && r.round() >= 0.0 && r.round() < 24.0
                })
            })
            .collect();
        let used: usize = out.masks.iter().map(|m| m.iter().filter(|&&v| v != 0).count()).sum();
        let lost = seen_by_all.iter().filter(|&&p| out.masks[0][p] == 0).count();
        println!(
            "merged {} points from {used} pixels; of view 0's {} pixels all five views see, {lost} are in no point (tolerance 0)",
            out.cloud.len(),
            seen_by_all.len()
        );
        assert_eq!(lost, 0);
        assert!(used >= 5 * out.cloud.len() && out.cloud.len() <= seen_by_all.len());
        assert!(out.cloud.points.iter().all(|p| (p[2] - 4.0).abs() < 1e-5));
        assert_eq!(out.normals.as_ref().map(Vec::len), Some(out.cloud.len()));

        // a normal check of 10 degrees splits the chains when one view's normals disagree
        let mut tilted = views;
        tilted[2].normals = Some(vec![[0.0, 0.5f32.sin(), -0.5f32.cos()]; 32 * 24]);
        let p = MergeParams {
            max_normal_deg: Some(10.0),
            ..Default::default()
        };
        let out2 = merge_views(&tilted, &p, |_| {});
        let used2: usize = out2.masks.iter().map(|m| m.iter().filter(|&&v| v != 0).count()).sum();
        // (the other four views give chains of 4 pixels, one per view, below min_pixels 5)
        println!(
            "with view 2's normals 28.6 deg off: {} points from {used2} pixels",
            out2.cloud.len()
        );
        assert!(used2 < used, "the normal check must reject view 2's pixels");
    }

    #[test]
    fn median_is_colmaps() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
    }
}
