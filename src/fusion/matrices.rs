//! The per-pair and per-view matrices of the fusion, composed in f64 on the host
//! (numpy promotes the reference fusion's geometry to f64), then rounded once to
//! f32 for the kernels.

use crate::error::{Error, Result};
use crate::io::camera::Camera;

type M3 = [[f64; 3]; 3];
type M4 = [[f64; 4]; 4];

/// Inverse of an N×N matrix by Gauss–Jordan elimination with partial pivoting.
fn inverse<const N: usize>(m: &[[f64; N]; N]) -> Option<[[f64; N]; N]> {
    let mut a = *m;
    let mut inv = [[0f64; N]; N];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let scale = m.iter().flatten().fold(0f64, |s, v| s.max(v.abs()));
    for col in 0..N {
        let piv = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        let pv = a[piv][col].abs();
        if pv.is_nan() || pv <= 1e-12 * scale {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let p = a[col][col];
        for k in 0..N {
            a[col][k] /= p;
            inv[col][k] /= p;
        }
        for r in 0..N {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    for k in 0..N {
                        a[r][k] -= f * a[col][k];
                        inv[r][k] -= f * inv[col][k];
                    }
                }
            }
        }
    }
    Some(inv)
}

fn mul<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut c = [[0f64; N]; N];
    for i in 0..N {
        for j in 0..N {
            c[i][j] = (0..N).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn rot(m: &M4) -> M3 {
    [
        [m[0][0], m[0][1], m[0][2]],
        [m[1][0], m[1][1], m[1][2]],
        [m[2][0], m[2][1], m[2][2]],
    ]
}

fn trans(m: &M4) -> [f64; 3] {
    [m[0][3], m[1][3], m[2][3]]
}

fn mv(a: &M3, v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
}

/// `[A | b]` as three f32 rows of 4.
fn rows(a: &M3, b: &[f64; 3]) -> [[f32; 4]; 3] {
    [0, 1, 2].map(|i| [a[i][0] as f32, a[i][1] as f32, a[i][2] as f32, b[i] as f32])
}

/// A camera in f64 with its inverses.
#[derive(Clone, Copy, Debug)]
pub struct CameraF64 {
    pub k: M3,
    pub k_inv: M3,
    pub e: M4,
    pub e_inv: M4,
}

impl CameraF64 {
    /// `name` is used in the error when K or E is singular.
    pub fn new(cam: &Camera, name: &str) -> Result<CameraF64> {
        let k: M3 = cam.intrinsic.map(|r| r.map(f64::from));
        let e: M4 = cam.extrinsic.map(|r| r.map(f64::from));
        let k_inv = inverse(&k).ok_or_else(|| Error::Invalid(format!("{name}: intrinsic matrix is singular")))?;
        let e_inv = inverse(&e).ok_or_else(|| Error::Invalid(format!("{name}: extrinsic matrix is singular")))?;
        Ok(CameraF64 { k, k_inv, e, e_inv })
    }
}

/// What the reprojection kernel needs for one (reference, source) pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairMatrices {
    /// `[B | c]`: source-image homogeneous position of reference pixel `q` at depth `d` is `d·B·q + c`.
    pub to_src: [[f32; 4]; 3],
    /// Row 2 of `[C | e]`: reference-camera depth of source pixel `r` at source depth `s` is `s·C₂·r + e₂`.
    pub back_z: [f32; 4],
    /// `[F | g]`: reference-image homogeneous position of that point, `s·F·r + g`.
    pub to_ref: [[f32; 4]; 3],
}

impl PairMatrices {
    pub fn new(r: &CameraF64, j: &CameraF64) -> PairMatrices {
        // reference camera -> source camera, and back
        let m = mul(&j.e, &r.e_inv);
        let b = mul(&j.k, &mul(&rot(&m), &r.k_inv));
        let c = mv(&j.k, &trans(&m));
        let n = mul(&r.e, &j.e_inv);
        let cm = mul(&rot(&n), &j.k_inv);
        let e = trans(&n);
        let f = mul(&r.k, &cm);
        let g = mv(&r.k, &e);
        let back = rows(&cm, &e);
        PairMatrices {
            to_src: rows(&b, &c),
            back_z: back[2],
            to_ref: rows(&f, &g),
        }
    }

    /// The uniform block of `fuse_reproject.wgsl` with the two thresholds.
    pub fn bytes(&self, geo_pixel: f32, geo_depth: f32) -> Vec<u8> {
        let p = PairParams {
            to_src: self.to_src,
            back_z: self.back_z,
            to_ref: self.to_ref,
            thr: [geo_pixel, geo_depth, 0.0, 0.0],
        };
        bytemuck::bytes_of(&p).to_vec()
    }
}

/// `struct PairParams` of `shaders/fusion/fuse_reproject.wgsl`, field for field (its size is
/// checked against naga's layout of the WGSL struct in `tests/shaders_validate.rs`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PairParams {
    pub to_src: [[f32; 4]; 3],
    pub back_z: [f32; 4],
    pub to_ref: [[f32; 4]; 3],
    /// (pixel threshold, relative depth threshold, -, -)
    pub thr: [f32; 4],
}

/// `struct FinalParams` of `shaders/fusion/fuse_final.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FinalParams {
    pub to_world: [[f32; 4]; 3],
    /// (photometric threshold, minimum consistent views, -, -)
    pub thr: [f32; 4],
}

/// `[A | b]`: world position of reference pixel `q` at depth `d` is `d·A·q + b`.
pub fn to_world(r: &CameraF64) -> [[f32; 4]; 3] {
    rows(&mul(&rot(&r.e_inv), &r.k_inv), &trans(&r.e_inv))
}

/// The uniform block of `fuse_final.wgsl`.
pub fn final_bytes(to_world: &[[f32; 4]; 3], photo: f32, geo_views: u32) -> Vec<u8> {
    let p = FinalParams {
        to_world: *to_world,
        thr: [photo, geo_views as f32, 0.0, 0.0],
    };
    bytemuck::bytes_of(&p).to_vec()
}

/// For tests: a camera looking down +z, shifted by `tx` along x (`X_cam = X_world + (tx, 0, 0)`),
/// focal length `f` and principal point `(cx, cy)`.
#[cfg(test)]
pub(crate) fn shifted_camera(tx: f32, f: f32, cx: f32, cy: f32) -> CameraF64 {
    let mut extrinsic = [[0f32; 4]; 4];
    for (i, row) in extrinsic.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    extrinsic[0][3] = tx;
    let c = Camera {
        extrinsic,
        intrinsic: [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]],
        depth_min: 1.0,
        depth_max: 10.0,
    };
    CameraF64::new(&c, "test camera").unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_round_trips() {
        let m: M4 = [
            [0.02, 0.98, -0.18, -0.07],
            [0.99, -0.01, 0.05, 0.02],
            [0.05, -0.18, -0.98, 0.61],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let i = inverse(&m).unwrap();
        let p = mul(&m, &i);
        for (r, row) in p.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert!(inverse(&[[1.0, 2.0], [2.0, 4.0]]).is_none());
    }
}
