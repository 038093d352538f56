//! Per-stage projection matrices and source-from-reference homographies (SPEC 1.5, 3.3 d1).

use crate::io::camera::Camera;

pub type Mat4 = [[f64; 4]; 4];

/// `P_s = [K_s E[0:3]; E[3]]` with `K_s` = K with rows 0 and 1 scaled by 2^-s.
pub fn projection(cam: &Camera, stage: usize) -> Mat4 {
    let s = 0.5f64.powi(stage as i32);
    let mut k = [[0f64; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            k[r][c] = cam.intrinsic[r][c] as f64 * if r < 2 { s } else { 1.0 };
        }
    }
    let e = cam.extrinsic.map(|row| row.map(|v| v as f64));
    let mut p = [[0f64; 4]; 4];
    for r in 0..3 {
        for c in 0..4 {
            p[r][c] = (0..3).map(|i| k[r][i] * e[i][c]).sum();
        }
    }
    p[3] = e[3];
    p
}

pub fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut m = [[0f64; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            m[r][c] = (0..4).map(|i| a[r][i] * b[i][c]).sum();
        }
    }
    m
}

/// Inverse of a 4x4 matrix by Gauss-Jordan elimination with partial pivoting.
pub fn invert(m: &Mat4) -> Option<Mat4> {
    let mut a = *m;
    let mut inv = [[0f64; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let piv = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let d = a[col][col];
        for c in 0..4 {
            a[col][c] /= d;
            inv[col][c] /= d;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                for c in 0..4 {
                    a[r][c] -= f * a[col][c];
                    inv[r][c] -= f * inv[col][c];
                }
            }
        }
    }
    Some(inv)
}

/// `[R | t]` rows of `P_src * P_ref^-1` at a stage, as f32, for the warping kernels.
pub fn warp_rows(reference: &Camera, source: &Camera, stage: usize) -> Option<[[f32; 4]; 3]> {
    let m = mul(&projection(source, stage), &invert(&projection(reference, stage))?);
    Some([0, 1, 2].map(|r| m[r].map(|v| v as f32)))
}
