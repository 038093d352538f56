//! Per-stage projection matrices and source-from-reference homographies (SPEC 1.5, 3.3 d1).

use crate::io::camera::Camera;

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
    #[allow(clippy::needless_range_loop)] // torch.inverse's LU order, written as it is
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_inverse_inverts() {
        let m: Mat4f = [
            [1520.4, 0.0, 302.3, 12.0],
            [0.0, 1525.9, 246.9, -3.0],
            [0.05, -0.18, -0.98, 0.61],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let p = mul_f32(&m, &invert_f32(&m).unwrap());
        let err = (0..4)
            .flat_map(|r| (0..4).map(move |c| (r, c)))
            .map(|(r, c)| (p[r][c] - if r == c { 1.0 } else { 0.0 }).abs())
            .fold(0f32, f32::max);
        println!("max |M M^-1 - I| = {err:e}");
        assert!(err < 1e-4);
        assert!(invert_f32(&[[0.0; 4]; 4]).is_none());
    }
}
