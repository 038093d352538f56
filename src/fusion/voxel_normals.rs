//! Normals from the scene's depth in 3-D (issue 21, part 3). Every view's depth is
//! back-projected into one world-space grid of voxels holding running sums of their points;
//! a voxel's normal is the least-squares plane of the points in the 3×3×3 voxels around it,
//! and a pixel takes the normal of the voxel its point falls in, turned to face its camera.
//! Two views that see one surface point read the same voxels, so their normals agree, which
//! is what COLMAP's fusion asks of them (`max_normal_error`, 10°); a plane fit to each view's
//! own depth leaves each view with its own noise. Points across a depth edge are apart in
//! 3-D, so the fit does not mix the two surfaces as an image-space window can.
//!
//! The voxel edge is [`VOXEL_FOOTPRINTS`] times the scene's median pixel footprint (depth /
//! focal length), so a plane is fitted over about 18 pixels' width; a pixel's normal is
//! blended trilinearly from the 8 voxels around its point, so it changes smoothly where the
//! surface curves instead of jumping at voxel faces.
//! Everything runs on the host in f64; the result does not depend on the order in which
//! voxels are visited, only on the order of the views added.

use std::collections::HashMap;

use super::load::DepthDir;
use super::matrices::CameraF64;
use super::{DepthView, FusionParams, consensus_depth};
use crate::error::Result;
use crate::io::colmap::dense::{normals_at, symmetric_eigen3};

/// Voxel edge in median pixel footprints (chosen on the temple, see docs/colmap.md).
pub const VOXEL_FOOTPRINTS: f64 = 6.0;

/// Points a neighbourhood needs before its plane is trusted.
const MIN_POINTS: f64 = 8.0;

/// Running sums of the points in one voxel, relative to the voxel's corner.
#[derive(Clone, Copy, Default)]
struct Sums {
    n: f64,
    s: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    m: [f64; 6],
}

impl Sums {
    fn add(&mut self, p: [f64; 3]) {
        self.n += 1.0;
        for (s, v) in self.s.iter_mut().zip(p) {
            *s += v;
        }
        let [x, y, z] = p;
        for (m, v) in self.m.iter_mut().zip([x * x, x * y, x * z, y * y, y * z, z * z]) {
            *m += v;
        }
    }

    /// Adds `o`, whose sums are relative to a corner `d` away from this one's.
    fn merge(&mut self, o: &Sums, d: [f64; 3]) {
        self.n += o.n;
        for ((s, os), di) in self.s.iter_mut().zip(o.s).zip(d) {
            *s += os + o.n * di;
        }
        let pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];
        for (k, (i, j)) in pairs.into_iter().enumerate() {
            self.m[k] += o.m[k] + o.s[i] * d[j] + d[i] * o.s[j] + o.n * d[i] * d[j];
        }
    }

    /// The unit normal of the best plane, if the points are spread over one.
    fn plane_normal(&self) -> Option<[f64; 3]> {
        if self.n < MIN_POINTS {
            return None;
        }
        let mean = self.s.map(|v| v / self.n);
        let c = |k: usize, i: usize, j: usize| self.m[k] / self.n - mean[i] * mean[j];
        let (xx, xy, xz, yy, yz, zz) = (c(0, 0, 0), c(1, 0, 1), c(2, 0, 2), c(3, 1, 1), c(4, 1, 2), c(5, 2, 2));
        let (vals, vecs) = symmetric_eigen3([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]);
        let mut o = [0usize, 1, 2];
        o.sort_by(|&a, &b| vals[a].total_cmp(&vals[b]));
        // a plane: two large spreads and a clearly smaller third
        if vals[o[1]].is_nan() || vals[o[1]] <= 0.0 || vals[o[0]] > 0.25 * vals[o[1]] {
            return None;
        }
        let n = [0, 1, 2].map(|i| vecs[i][o[0]]);
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        (len > 0.0).then(|| n.map(|v| v / len))
    }
}

/// Smallest cosine by which a normal faces its camera ([`facing`]).
const MIN_FACING: f64 = 1e-3;

/// Unit normal `n` turned to face the camera that sees point `c` (camera coordinates); one
/// seen edge-on is tilted towards the camera until it faces it by a cosine of [`MIN_FACING`],
/// so that the sign survives rounding to f32 (COLMAP and our tests read it).
fn facing(n: [f64; 3], c: [f64; 3]) -> [f32; 3] {
    let len = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    let ray = c.map(|v| v / len);
    let cos = n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2];
    let n = if cos > 0.0 { n.map(|v| -v) } else { n };
    let cos = -cos.abs();
    if cos <= -MIN_FACING {
        return n.map(|v| v as f32);
    }
    let t = [0, 1, 2].map(|i| n[i] - (cos + MIN_FACING) * ray[i]);
    let l = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    t.map(|v| (v / l) as f32)
}

/// One view's depth map with its camera, as [`VoxelNormals`] reads it.
#[derive(Clone, Copy)]
pub struct ViewDepth<'a> {
    pub camera: &'a CameraF64,
    pub width: usize,
    pub height: usize,
    /// Row-major; pixels with a depth that is not finite and positive are skipped.
    pub depth: &'a [f32],
}

impl ViewDepth<'_> {
    /// Camera-space point of pixel `p`, if its depth is usable.
    fn camera_point(&self, p: usize) -> Option<[f64; 3]> {
        let d = self.depth[p] as f64;
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        let q = [(p % self.width) as f64, (p / self.width) as f64, 1.0];
        let k = &self.camera.k_inv;
        Some([0, 1, 2].map(|i| d * (k[i][0] * q[0] + k[i][1] * q[1] + k[i][2] * q[2])))
    }

    fn world_point(&self, c: [f64; 3]) -> [f64; 3] {
        let e = &self.camera.e_inv;
        [0, 1, 2].map(|i| e[i][0] * c[0] + e[i][1] * c[1] + e[i][2] * c[2] + e[i][3])
    }

    /// Median of depth / fx over a sample of the usable pixels (`None` if there are none).
    pub fn footprint(&self) -> Option<f64> {
        let fx = self.camera.k[0][0].abs();
        let step = (self.depth.len() / 4096).max(1);
        let mut f: Vec<f64> = (0..self.depth.len())
            .step_by(step)
            .filter_map(|p| self.camera_point(p).map(|c| c[2] / fx))
            .collect();
        if f.is_empty() {
            return None;
        }
        let mid = f.len() / 2;
        Some(*f.select_nth_unstable_by(mid, f64::total_cmp).1)
    }
}

/// The world-space grid of point sums and, once [`VoxelNormals::finish`]ed, a normal per voxel.
pub struct VoxelNormals {
    size: f64,
    cells: HashMap<[i32; 3], Sums>,
    normals: HashMap<[i32; 3], [f64; 3]>,
}

impl VoxelNormals {
    /// A grid of voxels `size` on a side (world units).
    pub fn new(size: f64) -> VoxelNormals {
        VoxelNormals {
            size,
            cells: HashMap::new(),
            normals: HashMap::new(),
        }
    }

    /// A grid sized [`VOXEL_FOOTPRINTS`] times the median of the views' pixel footprints.
    pub fn for_views(views: &[ViewDepth]) -> Option<VoxelNormals> {
        let mut f: Vec<f64> = views.iter().filter_map(ViewDepth::footprint).collect();
        if f.is_empty() {
            return None;
        }
        let mid = f.len() / 2;
        let size = VOXEL_FOOTPRINTS * *f.select_nth_unstable_by(mid, f64::total_cmp).1;
        (size.is_finite() && size > 0.0).then(|| VoxelNormals::new(size))
    }

    /// The voxel of world point `w` and the point relative to its corner.
    fn cell(&self, w: [f64; 3]) -> Option<([i32; 3], [f64; 3])> {
        let f = w.map(|v| (v / self.size).floor());
        if f.iter().any(|v| v.is_nan() || v.abs() >= i32::MAX as f64) {
            return None;
        }
        Some((f.map(|v| v as i32), [0, 1, 2].map(|i| w[i] - f[i] * self.size)))
    }

    /// Adds the view's pixels for which `keep(p)` holds.
    pub fn add_view(&mut self, v: ViewDepth, keep: impl Fn(usize) -> bool) {
        for p in 0..v.depth.len() {
            if !keep(p) {
                continue;
            }
            if let Some((key, rel)) = v.camera_point(p).and_then(|c| self.cell(v.world_point(c))) {
                self.cells.entry(key).or_default().add(rel);
            }
        }
    }

    /// Fits a plane to the 27-voxel neighbourhood of every occupied voxel.
    pub fn finish(&mut self) {
        let mut normals = HashMap::with_capacity(self.cells.len());
        for &key in self.cells.keys() {
            let mut all = Sums::default();
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let k = [key[0] + dx, key[1] + dy, key[2] + dz];
                        if let Some(s) = self.cells.get(&k) {
                            all.merge(s, [dx, dy, dz].map(|d| d as f64 * self.size));
                        }
                    }
                }
            }
            if let Some(n) = all.plane_normal() {
                normals.insert(key, n);
            }
        }
        self.normals = normals;
    }

    /// Voxels with a normal.
    pub fn len(&self) -> usize {
        self.normals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.normals.is_empty()
    }

    /// The world normal at `w`: the voxels' normals blended trilinearly between the centres
    /// of the 8 voxels around it (each turned to agree with the heaviest), so that points a
    /// pixel apart get normals that differ by little even where the surface curves.
    fn normal_at(&self, w: [f64; 3]) -> Option<[f64; 3]> {
        let u = w.map(|v| v / self.size - 0.5);
        let base = u.map(f64::floor);
        if base.iter().any(|v| v.is_nan() || v.abs() >= (i32::MAX - 1) as f64) {
            return None;
        }
        let frac = [0, 1, 2].map(|i| u[i] - base[i]);
        let mut found: Vec<(f64, [f64; 3])> = Vec::with_capacity(8);
        for c in 0..8 {
            let bit: [i32; 3] = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
            let key = [0, 1, 2].map(|i| base[i] as i32 + bit[i]);
            if let Some(n) = self.normals.get(&key) {
                let wt: f64 = (0..3).map(|i| if bit[i] == 1 { frac[i] } else { 1.0 - frac[i] }).product();
                found.push((wt, *n));
            }
        }
        let &(_, lead) = found.iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
        let mut sum = [0f64; 3];
        for (wt, n) in &found {
            let sign = if n[0] * lead[0] + n[1] * lead[1] + n[2] * lead[2] < 0.0 {
                -1.0
            } else {
                1.0
            };
            for i in 0..3 {
                sum[i] += sign * wt * n[i];
            }
        }
        let len = (sum[0] * sum[0] + sum[1] * sum[1] + sum[2] * sum[2]).sqrt();
        (len > 1e-12).then(|| sum.map(|v| v / len))
    }

    /// Per pixel of `v`: the unit normal at its point ([`Self::normal_at`]) in camera
    /// coordinates, facing the camera, or `None` where the depth is unusable or no voxel
    /// around the point has a plane.
    pub fn view_normals(&self, v: ViewDepth) -> Vec<Option<[f32; 3]>> {
        let e = &v.camera.e;
        (0..v.depth.len())
            .map(|p| {
                let c = v.camera_point(p)?;
                let n = self.normal_at(v.world_point(c))?;
                let nc = [0, 1, 2].map(|i| e[i][0] * n[0] + e[i][1] * n[1] + e[i][2] * n[2]);
                Some(facing(nc, c))
            })
            .collect()
    }
}

/// The normals of a scene's reference views from the voxel grid of their multi-view consensus
/// depths ([`super::consensus_depth`] with the default thresholds), holding each view and its
/// consensus on the host (about 15 bytes per pixel per view), so that a fusion that needs
/// the normals reads each reference once ([`SceneNormals::view`]). Pixels whose voxel has no
/// plane fall back to the image-space plane fit of their view's consensus ([`normals_at`]).
pub struct SceneNormals {
    grid: VoxelNormals,
    views: Vec<(u32, DepthView, CameraF64, Vec<f32>)>,
}

impl SceneNormals {
    /// Builds the grid from the reference views of `plan` (sources without a depth map are
    /// left out of each consensus); only pixels with `confidence > min_confidence` add points.
    pub fn build(dir: &mut DepthDir, plan: &[(u32, Vec<u32>)], min_confidence: f32) -> Result<SceneNormals> {
        let mut views = Vec::with_capacity(plan.len());
        for (r, srcs) in plan {
            let reference = dir.reference(*r)?;
            let mut held = Vec::with_capacity(srcs.len());
            for &s in srcs {
                if dir.depth_path(s).is_file() {
                    held.push(dir.source(s)?);
                }
            }
            let refs: Vec<&DepthView> = held.iter().map(|v| &**v).collect();
            let consensus = consensus_depth(&reference, &refs, &FusionParams::default())?;
            let cam = CameraF64::new(&reference.camera, &reference.name)?;
            views.push((*r, reference, cam, consensus));
        }
        let all: Vec<ViewDepth> = views
            .iter()
            .map(|(_, v, camera, depth)| ViewDepth {
                camera,
                width: v.width,
                height: v.height,
                depth,
            })
            .collect();
        let mut grid = VoxelNormals::for_views(&all).unwrap_or_else(|| VoxelNormals::new(1.0));
        for (vd, (_, v, _, _)) in all.iter().zip(&views) {
            grid.add_view(*vd, |p| v.confidence[p] > min_confidence);
        }
        grid.finish();
        drop(all);
        Ok(SceneNormals { grid, views })
    }

    /// Reference view `id` as it was read (depth, confidence, colours, camera).
    pub fn view(&self, id: u32) -> Option<&DepthView> {
        self.views.iter().find(|(r, ..)| *r == id).map(|(_, v, ..)| v)
    }

    /// Reference view `id`: from `normals` when they hold it, else read through `dir`.
    pub fn reference_of(normals: Option<&SceneNormals>, dir: &mut DepthDir, id: u32) -> Result<DepthView> {
        match normals.and_then(|sn| sn.view(id)) {
            Some(v) => Ok(v.clone()),
            None => dir.reference(id),
        }
    }

    /// Voxel edge and voxels with a normal.
    pub fn grid_size(&self) -> (f64, usize) {
        (self.grid.size, self.grid.len())
    }

    /// View `id`'s normals in camera coordinates (zero where its consensus depth is unusable),
    /// and how many came from the voxel grid; `None` for a view not in the plan.
    pub fn normals(&self, id: u32) -> Option<(Vec<[f32; 3]>, usize)> {
        let (_, v, cam, consensus) = self.views.iter().find(|(r, ..)| *r == id)?;
        let vd = ViewDepth {
            camera: cam,
            width: v.width,
            height: v.height,
            depth: consensus,
        };
        let voxel = self.grid.view_normals(vd);
        let misses: Vec<u8> = voxel.iter().map(|n| if n.is_none() { 255 } else { 0 }).collect();
        let mut fallback = normals_at(consensus, v.width, v.height, &v.camera.intrinsic, &misses).into_iter();
        let from_grid = voxel.iter().filter(|n| n.is_some()).count();
        let out = voxel
            .into_iter()
            .map(|n| n.unwrap_or_else(|| fallback.next().unwrap_or([0.0; 3])))
            .collect();
        Some((out, from_grid))
    }

    /// View `id`'s normals in world coordinates (`Rᵀ n` of [`Self::normals`]).
    pub fn world(&self, id: u32) -> Option<Vec<[f32; 3]>> {
        let (n, _) = self.normals(id)?;
        let (_, v, ..) = self.views.iter().find(|(r, ..)| *r == id)?;
        let e = v.camera.extrinsic;
        Some(
            n.iter()
                .map(|c| [0, 1, 2].map(|j| e[0][j] * c[0] + e[1][j] * c[1] + e[2][j] * c[2]))
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(tx: f32) -> CameraF64 {
        crate::fusion::matrices::shifted_camera(tx, 100.0, 32.0, 24.0)
    }

    /// Depth of the plane z = 5 + 0.5 x (camera 0's frame) seen by a camera shifted by `tx`.
    fn plane_depth(w: usize, h: usize, tx: f64) -> Vec<f32> {
        // a pixel's ray r meets the plane where d = 5 + 0.5 (d r0 - tx)
        (0..w * h)
            .map(|p| ((5.0 - 0.5 * tx) / (1.0 - 0.5 * ((p % w) as f64 - 32.0) / 100.0)) as f32)
            .collect()
    }

    /// The angle between unit vectors, from atan2 (acos of an f32 dot product is 0.01° coarse).
    fn angle_deg(n: [f32; 3], t: [f64; 3]) -> f64 {
        let n = n.map(f64::from);
        let cross = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]];
        let sin = cross.iter().map(|v| v * v).sum::<f64>().sqrt();
        sin.atan2(n.iter().zip(t).map(|(a, b)| a * b).sum::<f64>()).to_degrees()
    }

    #[test]
    fn two_views_of_a_plane_get_its_normal() {
        let (w, h) = (64, 48);
        let cams = [camera(0.0), camera(-0.3)];
        let depths: Vec<Vec<f32>> = [0.0, -0.3].map(|t| plane_depth(w, h, t)).to_vec();
        let views: Vec<ViewDepth> = cams
            .iter()
            .zip(&depths)
            .map(|(camera, depth)| ViewDepth {
                camera,
                width: w,
                height: h,
                depth,
            })
            .collect();
        let mut grid = VoxelNormals::for_views(&views).unwrap();
        for v in &views {
            grid.add_view(*v, |_| true);
        }
        grid.finish();
        assert!(!grid.is_empty());
        // the plane z = 5 + 0.5 x has normal (0.5, 0, -1)/|.| facing the camera
        let truth = [0.5f64, 0.0, -1.0].map(|v| v / 1.25f64.sqrt());
        let mut worst = 0f64;
        let mut found = 0;
        for v in &views {
            for n in grid.view_normals(*v).into_iter().flatten() {
                worst = worst.max(angle_deg(n, truth));
                found += 1;
            }
        }
        println!(
            "voxel normals of a plane: {found} of {} pixels, worst error {worst:.6} deg (bound 1e-3)",
            2 * w * h
        );
        assert!(found > w * h, "only {found} pixels got a normal");
        assert!(worst < 1e-3, "worst error {worst} deg");
    }
}
