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

/// `[R | t]` rows of `P_src * P_ref^-1` at a stage, for the warping kernels.
///
/// Computed in f32 with an LU inverse, as PatchmatchNet does (torch float32):
/// the f32 inverse of a matrix with entries ~1e3 is off by ~1e-5 px in the warp
/// compared with exact arithmetic, and the reference tensors carry that error.
pub fn warp_rows(reference: &Camera, source: &Camera, stage: usize) -> Option<[[f32; 4]; 3]> {
    let m = mul_f32(&projection_f32(source, stage), &invert_f32(&projection_f32(reference, stage))?);
    Some([m[0], m[1], m[2]])
}

pub type Mat4f = [[f32; 4]; 4];

/// `P_s` in f32: K rows 0 and 1 scaled by 2^-s (exact), times E[0:3].
pub fn projection_f32(cam: &Camera, stage: usize) -> Mat4f {
    let s = 0.5f32.powi(stage as i32);
    let mut k = cam.intrinsic;
    for row in k.iter_mut().take(2) {
        for v in row.iter_mut() {
            *v *= s;
        }
    }
    let e = cam.extrinsic;
    let mut p = [[0f32; 4]; 4];
    for r in 0..3 {
        for c in 0..4 {
            p[r][c] = k[r][0] * e[0][c] + k[r][1] * e[1][c] + k[r][2] * e[2][c];
        }
    }
    p[3] = e[3];
    p
}

/// f32 4x4 product, each dot product summed as (p0 + p2) + (p1 + p3), the
/// order of torch's CPU matmul for 4x4 float32 (bit-identical on the temple cameras).
pub fn mul_f32(a: &Mat4f, b: &Mat4f) -> Mat4f {
    let mut m = [[0f32; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            let p = [0, 1, 2, 3].map(|k| a[r][k] * b[k][c]);
            m[r][c] = (p[0] + p[2]) + (p[1] + p[3]);
        }
    }
    m
}

/// f32 inverse by LU with partial pivoting (L scaled by the pivot's reciprocal)
/// and column-oriented triangular solves against the identity (LAPACK getrf +
/// getrs order). Agrees with torch.inverse to the bit on the temple cameras.
pub fn invert_f32(m: &Mat4f) -> Option<Mat4f> {
    let mut a = *m;
    let mut perm = [0usize, 1, 2, 3];
    for j in 0..4 {
        // first row with the largest |pivot| (LAPACK's isamax picks the first)
        let mut p = j;
        for i in j + 1..4 {
            if a[i][j].abs() > a[p][j].abs() {
                p = i;
            }
        }
        if a[p][j] == 0.0 || !a[p][j].is_finite() {
            return None;
        }
        a.swap(j, p);
        perm.swap(j, p);
        let r = 1.0 / a[j][j];
        for row in a.iter_mut().skip(j + 1) {
            row[j] *= r;
        }
        for i in j + 1..4 {
            for k in j + 1..4 {
                a[i][k] -= a[i][j] * a[j][k];
            }
        }
    }
    let mut b = [[0f32; 4]; 4];
    for (i, &p) in perm.iter().enumerate() {
        b[i][p] = 1.0;
    }
    for c in 0..4 {
        for k in 0..4 {
            for i in k + 1..4 {
                b[i][c] -= a[i][k] * b[k][c];
            }
        }
        for k in (0..4).rev() {
            b[k][c] *= 1.0 / a[k][k];
            for i in 0..k {
                b[i][c] -= a[i][k] * b[k][c];
            }
        }
    }
    Some(b)
}
