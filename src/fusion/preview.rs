//! A picture of a point cloud: the points splatted (z-buffered, 2×2 pixels) into a
//! pinhole camera, by default a scene camera turned about the cloud's median point,
//! so that the relief shows. On the host; for people, not for measurement.

use super::PointCloud;
use crate::io::camera::Camera;

/// Background of [`render_cloud`]'s pictures.
pub const BACKGROUND: [u8; 3] = [255, 255, 255];

/// The per-axis median of the points (NaN for an empty cloud).
pub fn median_point(cloud: &PointCloud) -> [f32; 3] {
    [0, 1, 2].map(|k| {
        let mut v: Vec<f32> = cloud.points.iter().map(|p| p[k]).filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return f32::NAN;
        }
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f32::total_cmp).1
    })
}

/// `cam` turned by `yaw_deg` about its own vertical (y) axis through `pivot` (world): the
/// scene is seen from the side by that angle, the pivot staying where it was in the image.
pub fn orbit(cam: &Camera, pivot: [f32; 3], yaw_deg: f32) -> Camera {
    let (s, c) = yaw_deg.to_radians().sin_cos();
    // rotation in camera coordinates about y
    let q = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    let e = cam.extrinsic;
    let r = |i: usize, j: usize| e[i][j];
    // pivot in camera coordinates: pc = R p + t
    let pc: [f32; 3] = [0, 1, 2].map(|i| r(i, 0) * pivot[0] + r(i, 1) * pivot[1] + r(i, 2) * pivot[2] + e[i][3]);
    // new X_cam = Q (R X + t − pc) + pc  =>  R' = Q R,  t' = Q (t − pc) + pc
    let mut out = *cam;
    for i in 0..3 {
        for j in 0..3 {
            out.extrinsic[i][j] = (0..3).map(|k| q[i][k] * r(k, j)).sum();
        }
        out.extrinsic[i][3] = (0..3).map(|k| q[i][k] * (e[k][3] - pc[k])).sum::<f32>() + pc[i];
    }
    out
}

/// The cloud seen by `cam` at `width`×`height` (RGB8, row-major): nearest point wins,
/// each drawn as 2×2 pixels; where nothing lands, [`BACKGROUND`].
pub fn render_cloud(cloud: &PointCloud, cam: &Camera, width: usize, height: usize) -> Vec<u8> {
    let mut z = vec![f32::INFINITY; width * height];
    let mut rgb = BACKGROUND.repeat(width * height);
    let (e, k) = (cam.extrinsic, cam.intrinsic);
    for (p, col) in cloud.points.iter().zip(&cloud.colors) {
        let xc: [f32; 3] = [0, 1, 2].map(|i| e[i][0] * p[0] + e[i][1] * p[1] + e[i][2] * p[2] + e[i][3]);
        if xc[2].is_nan() || xc[2] <= 0.0 {
            continue;
        }
        let u = (k[0][0] * xc[0] + k[0][1] * xc[1]) / xc[2] + k[0][2];
        let v = k[1][1] * xc[1] / xc[2] + k[1][2];
        if !(u.is_finite() && v.is_finite()) || u < 0.0 || v < 0.0 {
            continue;
        }
        let (u, v) = (u as usize, v as usize);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (x, y) = (u + dx, v + dy);
            if x < width && y < height && xc[2] < z[y * width + x] {
                z[y * width + x] = xc[2];
                rgb[3 * (y * width + x)..3 * (y * width + x) + 3].copy_from_slice(col);
            }
        }
    }
    rgb
}
