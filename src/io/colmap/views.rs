//! What the engine needs from a COLMAP model, per registered image: K, the world-to-camera
//! extrinsics, a depth range from its observed sparse points, and its source views ranked
//! by triangulation angle (the formulas of PatchmatchNet's `colmap_input.py`, with hash
//! maps of point ids instead of list scans).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::model::{ColmapCamera, ColmapImage, ColmapModel};
use crate::error::{Error, Result};

/// 3×3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// Rotation matrix of a unit quaternion `(w, x, y, z)` (normalised first, as COLMAP does);
/// `None` for a zero or non-finite quaternion.
pub fn quaternion_to_rotation(q: [f64; 4]) -> Option<Mat3> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    let [w, x, y, z] = q.map(|v| v / n);
    Some([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ])
}

/// Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix (Shepperd's method:
/// divide by the largest of the four candidate components, so it is stable everywhere).
pub fn rotation_to_quaternion(r: &Mat3) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let cands = [tr, r[0][0], r[1][1], r[2][2]];
    let k = (0..4).max_by(|&a, &b| cands[a].total_cmp(&cands[b])).unwrap_or(0);
    let q = match k {
        0 => {
            let s = 2.0 * (1.0 + tr).sqrt();
            [s / 4.0, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
        }
        1 => {
            let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt();
            [(r[2][1] - r[1][2]) / s, s / 4.0, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
        }
        2 => {
            let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt();
            [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, s / 4.0, (r[1][2] + r[2][1]) / s]
        }
        _ => {
            let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt();
            [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, s / 4.0]
        }
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// `R · p + t`.
pub fn transform(r: &Mat3, t: &[f64; 3], p: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + t[i])
}

/// Camera centre in world coordinates, `-Rᵀ t`.
pub fn camera_center(r: &Mat3, t: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|j| -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]))
}

/// Pinhole K of a camera: PINHOLE (`fx fy cx cy`) and SIMPLE_PINHOLE (`f cx cy`) directly.
/// Models with lens distortion are refused: the network assumes a pinhole camera, and
/// dropping the distortion terms would silently bend every ray.
pub fn intrinsic_matrix(cam: &ColmapCamera, cameras_file: &Path) -> Result<Mat3> {
    let p = &cam.params;
    let (fx, fy, cx, cy) = match (cam.model_name(), p.len()) {
        ("SIMPLE_PINHOLE", 3) => (p[0], p[0], p[1], p[2]),
        ("PINHOLE", 4) => (p[0], p[1], p[2], p[3]),
        (name, _) => {
            return Err(Error::format(
                cameras_file,
                None,
                format!(
                    "camera {} uses the {name} model, which has lens distortion; undistort the images first \
                     (`colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path WORKSPACE`) \
                     and give that workspace (its cameras are PINHOLE)",
                    cam.id
                ),
            ));
        }
    };
    if !(fx > 0.0 && fy > 0.0) {
        return Err(Error::format(
            cameras_file,
            None,
            format!("camera {}: focal lengths must be > 0, found {fx}, {fy}", cam.id),
        ));
    }
    Ok([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
}

/// World-to-camera rotation and translation of an image; refuses a degenerate quaternion.
pub fn image_pose(img: &ColmapImage, images_file: &Path) -> Result<(Mat3, [f64; 3])> {
    let r = quaternion_to_rotation(img.qvec).ok_or_else(|| {
        Error::format(
            images_file,
            None,
            format!("image {} ({}) has a zero rotation quaternion {:?}", img.id, img.name, img.qvec),
        )
    })?;
    Ok((r, img.tvec))
}

/// Lower and upper percentile of the sparse depths that bound an image's depth range.
pub const DEPTH_PERCENTILES: (f64, f64) = (0.01, 0.99);
/// Factors applied to those percentiles: `depth_min = p1 · 0.9`, `depth_max = p99 · 1.1`.
///
/// Why a margin: sparse points exist only where features were matched and triangulated, so
/// the surface an image sees reaches nearer and farther than its sparse points (untextured
/// walls and ground, object borders, background), and the percentiles themselves leave out
/// the nearest and farthest 1 %. The margin is relative, so it grows with distance as depth
/// uncertainty does, and PatchMatch samples in inverse depth, where ±10 % in depth adds about
/// the same share of hypotheses on both sides.
///
/// Why not more: PatchmatchNet's `colmap_input.py` uses 0.75 / 1.25, but the initial
/// hypotheses and the refinement steps are spread over the whole range, so a wider range
/// costs accuracy. Measured on the temple test (`--max-dim 320`, 3 views, relative error on
/// confident pixels against the full-size reference depth maps): the 90th percentile error is
/// 4.8–9.7 % with the scene's own box range, 9.3–13.8 % with 0.75 / 1.25, 6.2–10.6 % with
/// 0.9 / 1.1 and 4.4–8.5 % with 0.95 / 1.05; the median stays at 0.7–1.4 % throughout.
/// ±10 % keeps the tails close to the box range while leaving room for the surface the
/// sparse points miss (the temple's points come from dense depth maps and miss nothing, so
/// it cannot show the cost of a margin that is too small).
pub const DEPTH_MARGIN: (f64, f64) = (0.9, 1.1);

/// The depth range of `img` from the camera-space depth of its observed 3-D points:
/// the [`DEPTH_PERCENTILES`] (sorted depths, index `floor(n · q)`) times [`DEPTH_MARGIN`].
/// Points behind the camera are not counted. Refuses an image that sees no point.
pub fn depth_range(model: &ColmapModel, img: &ColmapImage, r: &Mat3, t: &[f64; 3], points_file: &Path) -> Result<(f64, f64)> {
    let mut zs: Vec<f64> = img
        .points2d
        .iter()
        .filter_map(|p| p.point3d_id)
        .filter_map(|id| model.points.get(&id))
        .map(|p| transform(r, t, &p.xyz)[2])
        .filter(|z| *z > 0.0)
        .collect();
    if zs.is_empty() {
        return Err(Error::format(
            points_file,
            None,
            format!(
                "no 3-D point in front of image {} ({}) is observed by it, so its depth range cannot be derived; \
                 triangulate points first (`colmap point_triangulator`)",
                img.id, img.name
            ),
        ));
    }
    zs.sort_by(f64::total_cmp);
    let at = |q: f64| zs[((zs.len() as f64 * q) as usize).min(zs.len() - 1)];
    Ok((at(DEPTH_PERCENTILES.0) * DEPTH_MARGIN.0, at(DEPTH_PERCENTILES.1) * DEPTH_MARGIN.1))
}

/// Parameters of the view-selection score (PatchmatchNet's defaults): per shared point with
/// triangulation angle θ (degrees), `exp(-(θ - θ0)² / (2σ²))` with `σ = σ1` for `θ <= θ0`
/// and `σ2` above.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewScore {
    pub theta0: f64,
    pub sigma1: f64,
    pub sigma2: f64,
}

impl Default for ViewScore {
    fn default() -> Self {
        ViewScore {
            theta0: 5.0,
            sigma1: 1.0,
            sigma2: 10.0,
        }
    }
}

impl ViewScore {
    /// The score of one point seen from camera centres `ci` and `cj`.
    pub fn point(&self, p: &[f64; 3], ci: &[f64; 3], cj: &[f64; 3]) -> f64 {
        let a = [0, 1, 2].map(|k| ci[k] - p[k]);
        let b = [0, 1, 2].map(|k| cj[k] - p[k]);
        let dot: f64 = (0..3).map(|k| a[k] * b[k]).sum();
        let na = a.iter().map(|v| v * v).sum::<f64>().sqrt();
        let nb = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        if na == 0.0 || nb == 0.0 {
            return 0.0;
        }
        let theta = (dot / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees();
        let s = if theta <= self.theta0 { self.sigma1 } else { self.sigma2 };
        (-(theta - self.theta0).powi(2) / (2.0 * s * s)).exp()
    }
}

/// Source views of every image, best first: the summed [`ViewScore`] over the points the two
/// images share, at most `max_sources` per image, only images that share a point. `centers`
/// holds each image's camera centre. Shared points are found through a hash map from point id
/// to the images observing it (each image's ids deduplicated through a hash set), so the cost
/// is the sum of squared track lengths, not images² × points. Points are visited in id order,
/// so the sums are the same on every run; ties are broken by the lower image id.
pub fn select_views(
    model: &ColmapModel,
    centers: &BTreeMap<u32, [f64; 3]>,
    score: ViewScore,
    max_sources: usize,
) -> BTreeMap<u32, Vec<(u32, f64)>> {
    let ids: Vec<u32> = model.images.keys().copied().filter(|id| centers.contains_key(id)).collect();
    let mut observers: HashMap<u64, Vec<usize>> = HashMap::new();
    for (k, id) in ids.iter().enumerate() {
        let seen: std::collections::HashSet<u64> = model.images[id].points2d.iter().filter_map(|p| p.point3d_id).collect();
        for pid in seen {
            observers.entry(pid).or_default().push(k);
        }
    }
    let mut point_ids: Vec<u64> = observers.keys().copied().filter(|p| model.points.contains_key(p)).collect();
    point_ids.sort_unstable();
    let mut sums: HashMap<(usize, usize), f64> = HashMap::new();
    for pid in point_ids {
        let obs = &observers[&pid];
        let xyz = &model.points[&pid].xyz;
        for (a, &i) in obs.iter().enumerate() {
            for &j in &obs[a + 1..] {
                let s = score.point(xyz, &centers[&ids[i]], &centers[&ids[j]]);
                *sums.entry((i.min(j), i.max(j))).or_insert(0.0) += s;
            }
        }
    }
    let mut per_image: Vec<Vec<(u32, f64)>> = vec![Vec::new(); ids.len()];
    for (&(i, j), &s) in &sums {
        per_image[i].push((ids[j], s));
        per_image[j].push((ids[i], s));
    }
    ids.iter()
        .zip(per_image)
        .map(|(&id, mut v)| {
            v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            v.truncate(max_sources);
            (id, v)
        })
        .collect()
}
