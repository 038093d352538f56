//! Our depth maps as a COLMAP dense workspace, so `colmap stereo_fusion` (or anything else
//! that reads COLMAP's dense layout) runs on them unchanged:
//!
//! ```text
//! OUT/images/{image name}                              links to the scene's images (copies where links fail)
//! OUT/sparse/{cameras,images,points3D}.{bin|txt}       the workspace's own model, copied; for an MVSNet scene
//!                                                      one written from its cameras (text, PINHOLE) with sparse
//!                                                      points sampled from the depth maps
//! OUT/stereo/depth_maps/{image name}.photometric.bin   the network's depth
//! OUT/stereo/depth_maps/{image name}.geometric.bin     the same, 0 (invalid) where confidence <= min_confidence
//! OUT/stereo/normal_maps/{image name}.{photometric,geometric}.bin   normals of those depth maps
//! OUT/stereo/patch-match.cfg                           per reference: its name, then its sources, comma-separated
//! OUT/stereo/fusion.cfg                                one reference image name per line
//! ```
//!
//! Maps are at the depth maps' size (with `--max-dim`, smaller than the images; COLMAP's
//! fusion scales K by depth size / image size itself). Normals are unit vectors in camera
//! coordinates facing the camera (`n · ray < 0`, COLMAP's convention), 0 where the depth is
//! invalid; see [`normals_from_depth`].

use std::path::{Path, PathBuf};

use super::array::write_array;
use super::model::{ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, MODEL_FILES, MODEL_FILES_4X, ModelFormat, Point2D};
use super::views::rotation_to_quaternion;
use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::pfm::read_pfm;
use crate::io::scene::{Scene, SceneLayout, ViewEntry, scale_camera};

/// Per-pixel unit normals (camera coordinates) of a row-major depth map seen through `k`.
///
/// Each pixel is back-projected to `P = d · K⁻¹ (x, y, 1)`. The normal is the least-squares
/// plane through the points of the [`FIT_RADIUS`] window around the pixel that lie on its side
/// of any depth edge: a neighbour `q` counts when `|d_q − d| ≤ (0.5 % + 1 % · r) · d` for
/// `r` its distance in pixels (a step larger than that is an edge). The plane's normal is the
/// covariance's eigenvector of the smallest eigenvalue, flipped to face the camera. Fewer
/// than [`FIT_MIN_POINTS`] points, or an ill-conditioned fit (a line of points), fall back to
/// the finite-difference normal: along each axis the tangent to whichever valid neighbour has
/// the closer depth. Noise in a network's depth is averaged over the window, so the normals of
/// two views of one surface agree the way COLMAP's fusion checks (within 10° by default);
/// finite differences of one pixel did not. Pixels with an invalid depth (not finite or
/// `<= 0`) or no valid neighbour on an axis get `[0, 0, 0]`.
pub fn normals_from_depth(depth: &[f32], w: usize, h: usize, k: &[[f32; 3]; 3]) -> Vec<[f32; 3]> {
    let map = DepthGeometry::new(depth, w, h, k);
    (0..w * h).map(|i| map.fitted_normal(i % w, i / w)).collect()
}

/// The finite-difference normals [`normals_from_depth`] falls back to (one pixel each way,
/// to the closer neighbour along each axis): noisier, kept for comparison.
pub fn finite_difference_normals(depth: &[f32], w: usize, h: usize, k: &[[f32; 3]; 3]) -> Vec<[f32; 3]> {
    let map = DepthGeometry::new(depth, w, h, k);
    (0..w * h).map(|i| map.normal(i % w, i / w)).collect()
}

/// Half-size of the plane-fit window of [`normals_from_depth`] (7×7 pixels).
pub const FIT_RADIUS: usize = 3;
/// Fewest points of a plane fit.
pub const FIT_MIN_POINTS: usize = 6;

/// [`normals_from_depth`] at the pixels where `mask` is non-zero only (row-major order).
pub fn normals_at(depth: &[f32], w: usize, h: usize, k: &[[f32; 3]; 3], mask: &[u8]) -> Vec<[f32; 3]> {
    assert_eq!(mask.len(), w * h, "normals_at: mask holds {} values, not {w}x{h}", mask.len());
    let map = DepthGeometry::new(depth, w, h, k);
    (0..w * h)
        .filter(|&i| mask[i] != 0)
        .map(|i| map.fitted_normal(i % w, i / w))
        .collect()
}

/// A depth map with its pinhole intrinsics, for back-projection and normals.
struct DepthGeometry<'a> {
    depth: &'a [f32],
    w: usize,
    h: usize,
    /// `fx, skew, cx, fy, cy` in f64.
    k: [f64; 5],
}

impl<'a> DepthGeometry<'a> {
    fn new(depth: &'a [f32], w: usize, h: usize, k: &[[f32; 3]; 3]) -> Self {
        assert_eq!(depth.len(), w * h, "normals: depth holds {} values, not {w}x{h}", depth.len());
        let k = [k[0][0], k[0][1], k[0][2], k[1][1], k[1][2]].map(|v| v as f64);
        DepthGeometry { depth, w, h, k }
    }

    fn d(&self, x: usize, y: usize) -> f32 {
        self.depth[y * self.w + x]
    }

    fn valid(&self, x: usize, y: usize) -> bool {
        let d = self.d(x, y);
        d.is_finite() && d > 0.0
    }

    fn point(&self, x: usize, y: usize) -> [f64; 3] {
        let [fx, s, cx, fy, cy] = self.k;
        let d = self.d(x, y) as f64;
        let yn = (y as f64 - cy) / fy;
        let xn = (x as f64 - cx - s * yn) / fx;
        [d * xn, d * yn, d]
    }

    /// Tangent from `(x, y)` to the valid neighbour among `cands` (position, direction sign)
    /// whose depth is closer.
    fn tangent(&self, x: usize, y: usize, cands: [(Option<(usize, usize)>, f64); 2]) -> Option<[f64; 3]> {
        let d = self.d(x, y);
        let ((nx, ny), sign) = cands
            .into_iter()
            .filter_map(|(c, sign)| c.filter(|&(a, b)| self.valid(a, b)).map(|c| (c, sign)))
            .min_by(|a, b| (self.d(a.0.0, a.0.1) - d).abs().total_cmp(&(self.d(b.0.0, b.0.1) - d).abs()))?;
        let (p, q) = (self.point(x, y), self.point(nx, ny));
        Some([0, 1, 2].map(|i| sign * (q[i] - p[i])))
    }

    /// The plane-fit normal of [`normals_from_depth`].
    fn fitted_normal(&self, x: usize, y: usize) -> [f32; 3] {
        if !self.valid(x, y) {
            return [0.0; 3];
        }
        let d0 = self.d(x, y) as f64;
        let r = FIT_RADIUS as isize;
        let mut pts = Vec::with_capacity((2 * FIT_RADIUS + 1).pow(2));
        for dy in -r..=r {
            for dx in -r..=r {
                let (qx, qy) = (x as isize + dx, y as isize + dy);
                if qx < 0 || qy < 0 || qx >= self.w as isize || qy >= self.h as isize {
                    continue;
                }
                let (qx, qy) = (qx as usize, qy as usize);
                let dist = ((dx * dx + dy * dy) as f64).sqrt();
                if self.valid(qx, qy) && (self.d(qx, qy) as f64 - d0).abs() <= (0.005 + 0.01 * dist) * d0 {
                    pts.push(self.point(qx, qy));
                }
            }
        }
        let fallback = || self.normal(x, y);
        if pts.len() < FIT_MIN_POINTS {
            return fallback();
        }
        let n = pts.len() as f64;
        let mean = [0, 1, 2].map(|i| pts.iter().map(|p| p[i]).sum::<f64>() / n);
        let mut cov = [[0f64; 3]; 3];
        for p in &pts {
            let c = [0, 1, 2].map(|i| p[i] - mean[i]);
            for i in 0..3 {
                for j in 0..3 {
                    cov[i][j] += c[i] * c[j];
                }
            }
        }
        let (vals, vecs) = symmetric_eigen3(cov);
        let order = {
            let mut o = [0usize, 1, 2];
            o.sort_by(|&a, &b| vals[a].total_cmp(&vals[b]));
            o
        };
        // a plane needs two large eigenvalues and a clearly smaller third
        if vals[order[1]].is_nan()
            || vals[order[1]] <= 0.0
            || vals[order[1]] < 1e-6 * vals[order[2]]
            || vals[order[0]] > 0.5 * vals[order[1]]
        {
            return fallback();
        }
        let nv = [0, 1, 2].map(|i| vecs[i][order[0]]);
        let p = self.point(x, y);
        let facing = if nv[0] * p[0] + nv[1] * p[1] + nv[2] * p[2] > 0.0 {
            -1.0
        } else {
            1.0
        };
        let len = nv.iter().map(|v| v * v).sum::<f64>().sqrt();
        nv.map(|v| (facing * v / len) as f32)
    }

    /// The finite-difference normal (see [`normals_from_depth`]).
    fn normal(&self, x: usize, y: usize) -> [f32; 3] {
        if !self.valid(x, y) {
            return [0.0; 3];
        }
        let (w, h) = (self.w, self.h);
        let tx = self.tangent(
            x,
            y,
            [((x + 1 < w).then(|| (x + 1, y)), 1.0), (x.checked_sub(1).map(|a| (a, y)), -1.0)],
        );
        let ty = self.tangent(
            x,
            y,
            [((y + 1 < h).then(|| (x, y + 1)), 1.0), (y.checked_sub(1).map(|b| (x, b)), -1.0)],
        );
        let (Some(a), Some(b)) = (tx, ty) else { return [0.0; 3] };
        let n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        let len = n.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(len > 0.0 && len.is_finite()) {
            return [0.0; 3];
        }
        let p = self.point(x, y);
        let facing = if n[0] * p[0] + n[1] * p[1] + n[2] * p[2] > 0.0 { -1.0 } else { 1.0 };
        n.map(|v| (facing * v / len) as f32)
    }
}

/// Eigenvalues and eigenvectors (columns) of a symmetric 3×3 matrix by cyclic Jacobi rotations.
pub fn symmetric_eigen3(mut a: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..32 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        let scale = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
        if off <= 1e-15 * scale || off == 0.0 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
            let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
            let (c, s) = (1.0 / (t * t + 1.0).sqrt(), t / (t * t + 1.0).sqrt());
            for row in a.iter_mut() {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (rp, rq) = (a[p], a[q]);
            for k in 0..3 {
                a[p][k] = c * rp[k] - s * rq[k];
                a[q][k] = s * rp[k] + c * rq[k];
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2]], v)
}

/// Per-pixel normals as a planar 3-channel array (COLMAP's normal-map layout).
pub fn planar_normals(normals: &[[f32; 3]]) -> Vec<f32> {
    (0..3).flat_map(|c| normals.iter().map(move |n| n[c])).collect()
}

/// What [`write_dense_workspace`] wrote.
#[derive(Clone, Debug, Default)]
pub struct DenseSummary {
    /// Reference views with depth and normal maps.
    pub views: usize,
    /// Images linked (or copied) into `images/`.
    pub images: usize,
    /// Sparse points written (MVSNet scenes; 0 when the workspace's own model was copied).
    pub sparse_points: usize,
    pub out: PathBuf,
}

impl std::fmt::Display for DenseSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "COLMAP dense workspace in {}: {} depth/normal map pairs, {} images",
            self.out.display(),
            self.views,
            self.images
        )?;
        if self.sparse_points > 0 {
            write!(f, ", sparse model with {} points from the depth maps", self.sparse_points)?;
        }
        Ok(())
    }
}

/// A view's image size, from the file's header.
fn image_size(view: &ViewEntry) -> Result<(usize, usize)> {
    let (w, h) = ::image::image_dimensions(&view.image_path)
        .map_err(|e| Error::format(&view.image_path, None, format!("cannot read the image size: {e}")))?;
    Ok((w as usize, h as usize))
}

/// A view's camera at a depth map's size (K scaled from the image size).
fn camera_at(view: &ViewEntry, w: usize, h: usize) -> Result<Camera> {
    let (iw, ih) = image_size(view)?;
    Ok(if (iw, ih) == (w, h) {
        view.camera
    } else {
        scale_camera(&view.camera, iw, ih, w, h)
    })
}

fn mkdir(d: &Path) -> Result<()> {
    std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))
}

fn same_file(a: &Path, b: &Path) -> bool {
    matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}

/// `dst` becomes a link to `src` (a copy where links are not possible); a file already at
/// `dst` is replaced unless it is `src` itself.
pub fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    if same_file(src, dst) {
        return Ok(());
    }
    if let Some(p) = dst.parent() {
        mkdir(p)?;
    }
    if dst.symlink_metadata().is_ok() {
        std::fs::remove_file(dst).map_err(|e| Error::io(dst, e))?;
    }
    let abs = src.canonicalize().map_err(|e| Error::io(src, e))?;
    #[cfg(unix)]
    if std::os::unix::fs::symlink(&abs, dst).is_ok() {
        return Ok(());
    }
    std::fs::copy(&abs, dst).map(|_| ()).map_err(|e| Error::io(dst, e))
}

/// Copies the scene's own model files into `sparse` (flat, as a dense workspace has them).
fn copy_model(loc: &super::ModelLocation, sparse: &Path) -> Result<()> {
    if same_file(&loc.dir, sparse) {
        return Ok(());
    }
    mkdir(sparse)?;
    let other = match loc.format {
        ModelFormat::Binary => "txt",
        ModelFormat::Text => "bin",
    };
    for stem in MODEL_FILES.iter().chain(&MODEL_FILES_4X) {
        // A stale model in the other format would shadow this one (COLMAP prefers .bin).
        let stale = sparse.join(format!("{stem}.{other}"));
        if stale.is_file() {
            std::fs::remove_file(&stale).map_err(|e| Error::io(&stale, e))?;
        }
        let src = loc.file(stem);
        if src.is_file() {
            let dst = sparse.join(src.file_name().unwrap_or_default());
            std::fs::copy(&src, &dst).map_err(|e| Error::io(&dst, e))?;
        }
    }
    Ok(())
}

/// One reference view's maps as read back from `infer`'s outputs.
struct RefMaps {
    id: u32,
    w: usize,
    h: usize,
    depth: Vec<f32>,
    confidence: Vec<f32>,
    camera: Camera,
}

fn read_maps(scene: &Scene, depths: &Path, id: u32) -> Result<RefMaps> {
    let v = scene
        .view(id)
        .ok_or_else(|| Error::Invalid(format!("view {id} is not part of the scene at {}", scene.root.display())))?;
    let dp = depths.join("depth_est").join(format!("{}.pfm", v.name));
    let cp = depths.join("confidence").join(format!("{}.pfm", v.name));
    let (w, h, depth) = read_pfm(&dp)?;
    let (cw, ch, confidence) = read_pfm(&cp)?;
    if (cw, ch) != (w, h) {
        return Err(Error::format(
            &cp,
            None,
            format!("confidence map is {cw}x{ch} but the depth map {} is {w}x{h}", dp.display()),
        ));
    }
    let camera = camera_at(v, w, h)?;
    Ok(RefMaps {
        id,
        w,
        h,
        depth,
        confidence,
        camera,
    })
}

/// The normals written for a view, in camera coordinates (e.g. from the scene's depth in 3-D,
/// `crate::fusion::voxel_normals`), or `None` for a plane fit to the view's own depth.
pub type ViewNormals<'a> = &'a dyn Fn(u32) -> Result<Option<Vec<[f32; 3]>>>;

/// An owned [`ViewNormals`].
pub type ViewNormalsFn<'a> = Box<dyn Fn(u32) -> Result<Option<Vec<[f32; 3]>>> + 'a>;

/// Writes one view's depth and normal maps (photometric and geometric): the normals are
/// `given` where there are some (zero where the written depth is 0).
fn write_maps(stereo: &Path, image_name: &str, m: &RefMaps, min_confidence: f32, given: Option<Vec<[f32; 3]>>) -> Result<()> {
    let geometric: Vec<f32> = m
        .depth
        .iter()
        .zip(&m.confidence)
        .map(|(&d, &c)| if c > min_confidence && d.is_finite() { d } else { 0.0 })
        .collect();
    let photometric: Vec<f32> = m.depth.iter().map(|&d| if d.is_finite() { d } else { 0.0 }).collect();
    if let Some(g) = &given
        && g.len() != m.w * m.h
    {
        return Err(Error::Invalid(format!(
            "view {}: {} normals for a {}x{} depth map",
            m.id,
            g.len(),
            m.w,
            m.h
        )));
    }
    for (kind, depth) in [("photometric", &photometric), ("geometric", &geometric)] {
        let file = format!("{image_name}.{kind}.bin");
        let dp = stereo.join("depth_maps").join(&file);
        let np = stereo.join("normal_maps").join(&file);
        for p in [&dp, &np] {
            if let Some(parent) = p.parent() {
                mkdir(parent)?;
            }
        }
        write_array(&dp, m.w, m.h, 1, depth)?;
        let mut normals = match &given {
            Some(g) => g.clone(),
            None => normals_from_depth(depth, m.w, m.h, &m.camera.intrinsic),
        };
        for (n, &d) in normals.iter_mut().zip(depth.iter()) {
            if d == 0.0 {
                *n = [0.0; 3];
            }
        }
        write_array(&np, m.w, m.h, 3, &planar_normals(&normals))?;
    }
    Ok(())
}

/// Every view with its image size, for the MVSNet-scene sparse model.
fn full_size_views(scene: &Scene) -> Result<Vec<(&ViewEntry, (usize, usize))>> {
    scene.views.iter().map(|v| Ok((v, image_size(v)?))).collect()
}

fn to_world(cam: &Camera, p: [f64; 3]) -> [f64; 3] {
    let e = cam.extrinsic.map(|r| r.map(|v| v as f64));
    let q = [p[0] - e[0][3], p[1] - e[1][3], p[2] - e[2][3]];
    [0, 1, 2].map(|j| e[0][j] * q[0] + e[1][j] * q[1] + e[2][j] * q[2])
}

fn project(cam: &Camera, x: &[f64; 3]) -> Option<[f64; 2]> {
    let e = cam.extrinsic.map(|r| r.map(|v| v as f64));
    let k = cam.intrinsic.map(|r| r.map(|v| v as f64));
    let c: [f64; 3] = [0, 1, 2].map(|i| e[i][0] * x[0] + e[i][1] * x[1] + e[i][2] * x[2] + e[i][3]);
    if c[2] <= 0.0 {
        return None;
    }
    let u = (k[0][0] * c[0] + k[0][1] * c[1] + k[0][2] * c[2]) / c[2];
    let v = (k[1][1] * c[1] + k[1][2] * c[2]) / c[2];
    Some([u, v])
}

/// About this many sparse points are sampled per reference view.
const POINTS_PER_VIEW: usize = 2000;

/// A COLMAP model of an MVSNet scene: one PINHOLE camera per view (image id = view id + 1),
/// and 3-D points sampled on a grid from each reference depth map where the confidence is
/// above `min_confidence`, observed by the reference and by each of its sources the point
/// projects into (COLMAP's fusion finds overlapping images through these shared points).
fn mvsnet_model(scene: &Scene, plan: &[(u32, Vec<u32>)], maps: &[RefMaps], min_confidence: f32) -> Result<ColmapModel> {
    let mut model = ColmapModel::default();
    let sizes = full_size_views(scene)?;
    let mut index = std::collections::HashMap::new();
    for (k, &(v, size)) in sizes.iter().enumerate() {
        add_pinhole_view(&mut model, k as u32 + 1, v, size)?;
        index.insert(v.id, k);
    }
    let mut next_id = 1u64;
    for m in maps {
        let Some((_, srcs)) = plan.iter().find(|(r, _)| *r == m.id) else {
            continue;
        };
        let stride = ((m.w * m.h) as f64 / POINTS_PER_VIEW as f64).sqrt().max(1.0) as usize;
        let k = m.camera.intrinsic.map(|r| r.map(|v| v as f64));
        for y in (stride / 2..m.h).step_by(stride) {
            for x in (stride / 2..m.w).step_by(stride) {
                let (d, c) = (m.depth[y * m.w + x] as f64, m.confidence[y * m.w + x]);
                if !(d > 0.0 && d.is_finite() && c > min_confidence) {
                    continue;
                }
                let yn = (y as f64 - k[1][2]) / k[1][1];
                let xn = (x as f64 - k[0][2] - k[0][1] * yn) / k[0][0];
                let world = to_world(&m.camera, [d * xn, d * yn, d]);
                let views = std::iter::once(&m.id)
                    .chain(srcs)
                    .filter_map(|id| index.get(id).map(|&vi| sizes[vi]));
                let obs = observations(&world, views);
                if obs.len() < 2 {
                    continue;
                }
                add_point(&mut model, next_id, world, obs);
                next_id += 1;
            }
        }
    }
    Ok(model)
}

/// Adds view `v` (of full-resolution `(w, h)`) to `model` as PINHOLE camera `cam_id` and
/// image `v.id + 1`.
fn add_pinhole_view(model: &mut ColmapModel, cam_id: u32, v: &ViewEntry, (w, h): (usize, usize)) -> Result<()> {
    let kk = v.camera.intrinsic;
    if kk[0][1] != 0.0 || kk[1][0] != 0.0 || kk[2] != [0.0, 0.0, 1.0] {
        return Err(Error::format(
            &v.cam_path,
            None,
            "the intrinsic matrix has skew, which a COLMAP PINHOLE camera cannot hold",
        ));
    }
    let image_id =
        v.id.checked_add(1)
            .ok_or_else(|| Error::Invalid(format!("view id {} has no COLMAP image id (id + 1 overflows)", v.id)))?;
    model.cameras.insert(
        cam_id,
        ColmapCamera {
            id: cam_id,
            model_id: 1,
            width: w as u64,
            height: h as u64,
            params: vec![kk[0][0] as f64, kk[1][1] as f64, kk[0][2] as f64, kk[1][2] as f64],
        },
    );
    let e = v.camera.extrinsic.map(|r| r.map(|x| x as f64));
    let r = [
        [e[0][0], e[0][1], e[0][2]],
        [e[1][0], e[1][1], e[1][2]],
        [e[2][0], e[2][1], e[2][2]],
    ];
    model.images.insert(
        image_id,
        ColmapImage {
            id: image_id,
            qvec: rotation_to_quaternion(&r),
            tvec: [e[0][3], e[1][3], e[2][3]],
            camera_id: cam_id,
            name: v.image_name.clone(),
            points2d: Vec::new(),
        },
    );
    Ok(())
}

/// The images (id, pixel) among `views` (with their full-resolution sizes) that `world`
/// projects into.
fn observations<'v>(world: &[f64; 3], views: impl Iterator<Item = (&'v ViewEntry, (usize, usize))>) -> Vec<(u32, [f64; 2])> {
    let mut obs = Vec::new();
    for (v, (w, h)) in views {
        if let Some([u, vv]) = project(&v.camera, world).filter(|[u, vv]| *u >= 0.0 && *vv >= 0.0 && *u < w as f64 && *vv < h as f64) {
            obs.push((v.id + 1, [u, vv]));
        }
    }
    obs
}

/// Adds 3-D point `id` at `world`, observed at `obs`, and its 2-D points to the images.
fn add_point(model: &mut ColmapModel, id: u64, world: [f64; 3], obs: Vec<(u32, [f64; 2])>) {
    let mut track = Vec::with_capacity(obs.len());
    for (img_id, xy) in obs {
        let img = model.images.get_mut(&img_id).expect("image inserted above");
        track.push((img_id, img.points2d.len() as u32));
        img.points2d.push(Point2D { xy, point3d_id: Some(id) });
    }
    model.points.insert(
        id,
        ColmapPoint {
            id,
            xyz: world,
            color: [128, 128, 128],
            error: 0.0,
            track,
        },
    );
}

/// Makes `out` a COLMAP dense workspace from the depth maps `infer` wrote to `depths`
/// (`depth_est/{name}.pfm`, `confidence/{name}.pfm`) for the reference views of `plan`.
/// Pixels with `confidence <= min_confidence` are invalid (0) in the `.geometric` maps.
pub fn write_dense_workspace(
    scene: &Scene,
    plan: &[(u32, Vec<u32>)],
    depths: &Path,
    out: &Path,
    min_confidence: f32,
    normals: ViewNormals<'_>,
) -> Result<DenseSummary> {
    if !min_confidence.is_finite() {
        return Err(Error::Invalid(format!(
            "the COLMAP confidence threshold must be finite, got {min_confidence}"
        )));
    }
    let stereo = out.join("stereo");
    mkdir(&stereo.join("depth_maps"))?;
    mkdir(&stereo.join("normal_maps"))?;
    let name_of = |id: u32| -> Result<&str> {
        scene
            .view(id)
            .map(|v| v.image_name.as_str())
            .ok_or_else(|| Error::Invalid(format!("view {id} is not part of the scene at {}", scene.root.display())))
    };
    let mut maps = Vec::with_capacity(plan.len());
    let (mut pm_cfg, mut fusion_cfg) = (String::new(), String::new());
    for (r, srcs) in plan {
        let m = read_maps(scene, depths, *r)?;
        write_maps(&stereo, name_of(*r)?, &m, min_confidence, normals(*r)?)?;
        maps.push(m);
        let names = srcs.iter().map(|s| name_of(*s)).collect::<Result<Vec<_>>>()?;
        pm_cfg.push_str(&format!("{}\n{}\n", name_of(*r)?, names.join(", ")));
        fusion_cfg.push_str(&format!("{}\n", name_of(*r)?));
    }
    crate::io::atomic::write_atomic(&stereo.join("patch-match.cfg"), pm_cfg.as_bytes())?;
    crate::io::atomic::write_atomic(&stereo.join("fusion.cfg"), fusion_cfg.as_bytes())?;
    for v in &scene.views {
        link_or_copy(&v.image_path, &out.join("images").join(&v.image_name))?;
    }
    let mut summary = DenseSummary {
        views: plan.len(),
        images: scene.views.len(),
        sparse_points: 0,
        out: out.to_path_buf(),
    };
    match &scene.layout {
        SceneLayout::Colmap(loc) => copy_model(loc, &out.join("sparse"))?,
        SceneLayout::MvsNet | SceneLayout::Transforms(_) => {
            let model = mvsnet_model(scene, plan, &maps, min_confidence)?;
            summary.sparse_points = model.points.len();
            let sparse = out.join("sparse");
            for stem in MODEL_FILES.iter().chain(&MODEL_FILES_4X) {
                let stale = sparse.join(format!("{stem}.bin"));
                if stale.is_file() {
                    std::fs::remove_file(&stale).map_err(|e| Error::io(&stale, e))?;
                }
            }
            super::write_model(&model, &sparse, ModelFormat::Text)?;
        }
    }
    Ok(summary)
}
