//! The small per-pixel MLPs of PatchmatchNet (feature-weight, pixel-wise
//! view-weight and similarity nets): 1x1x1 Conv3d G->16 + BN + ReLU,
//! 16->8 + BN + ReLU, then 8->1 with bias.

use std::sync::Arc;

use crate::gpu::{Gpu, GpuBuffer};

#[derive(Clone, Debug)]
pub struct Mlp {
    pub groups: usize,
    /// Packed `[W0 16xG][b0 16][W1 8x16][b1 8][w2 8][b2]`, BatchNorm folded.
    pub packed: Vec<f32>,
}

impl Mlp {
    /// Builds from unfolded parts: `w0 [16,G]`, BN0 (gamma, beta, mean, var),
    /// `w1 [8,16]`, BN1, `w2 [8]`, `b2`.
    pub fn fold(groups: usize, w0: &[f32], bn0: [&[f32]; 4], w1: &[f32], bn1: [&[f32]; 4], w2: &[f32], b2: f32) -> Mlp {
        let mut p = Vec::with_capacity(16 * groups + 16 + 128 + 8 + 8 + 1);
        let fold = |w: &[f32], bn: [&[f32]; 4], rows: usize, cols: usize, p: &mut Vec<f32>| {
            let a: Vec<f32> = (0..rows).map(|o| bn[0][o] / (bn[3][o] + 1e-5).sqrt()).collect();
            for o in 0..rows {
                for i in 0..cols {
                    p.push(w[o * cols + i] * a[o]);
                }
            }
            for o in 0..rows {
                p.push(bn[1][o] - bn[2][o] * a[o]);
            }
        };
        fold(w0, bn0, 16, groups, &mut p);
        fold(w1, bn1, 8, 16, &mut p);
        p.extend_from_slice(&w2[..8]);
        p.push(b2);
        Mlp { groups, packed: p }
    }

    /// Reference evaluation on the CPU (no final activation).
    pub fn cpu(&self, x: &[f32]) -> f32 {
        let g = self.groups;
        let p = &self.packed;
        let (b0, w1, b1, w2) = (16 * g, 16 * g + 16, 16 * g + 144, 16 * g + 152);
        let mut h1 = [0f32; 16];
        for i in 0..16 {
            let mut a = p[b0 + i];
            for j in 0..g {
                a = p[i * g + j].mul_add(x[j], a);
            }
            h1[i] = a.max(0.0);
        }
        let mut out = p[w2 + 8];
        for i in 0..8 {
            let mut a = p[b1 + i];
            for j in 0..16 {
                a = p[w1 + i * 16 + j].mul_add(h1[j], a);
            }
            out = p[w2 + i].mul_add(a.max(0.0), out);
        }
        out
    }

    /// The GPU layout (shaders/shared/mlp.wgsl): W0 transposed `[G][16]`, b0,
    /// W1 transposed `[16][8]`, b1, w2, b2 padded to a vec4.
    pub fn gpu_layout(&self) -> Vec<f32> {
        let g = self.groups;
        let p = &self.packed;
        let (b0, w1, b1, w2) = (16 * g, 16 * g + 16, 16 * g + 144, 16 * g + 152);
        let mut v = Vec::with_capacity(16 * g + 16 + 128 + 8 + 8 + 4);
        for j in 0..g {
            for i in 0..16 {
                v.push(p[i * g + j]);
            }
        }
        v.extend_from_slice(&p[b0..b0 + 16]);
        for j in 0..16 {
            for i in 0..8 {
                v.push(p[w1 + i * 16 + j]);
            }
        }
        v.extend_from_slice(&p[b1..b1 + 8]);
        v.extend_from_slice(&p[w2..w2 + 8]);
        v.extend_from_slice(&[p[w2 + 8], 0.0, 0.0, 0.0]);
        v
    }

    pub fn to_gpu(&self, gpu: &Gpu) -> Arc<GpuBuffer> {
        gpu.uniform(bytemuck::cast_slice(&self.gpu_layout()))
    }
}
