//! Deterministic reductions and fills shared by the training kernels.
//!
//! No float atomics: a reduction is a kernel that writes partial sums into a
//! `[rows, chunks]` matrix, each over a fixed range in a fixed order, then
//! [`ReduceRows`] adds each row up in chunk order. Same inputs, same
//! bits, on every run and every device.

use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::{uniform, word};

/// `struct P` of reduce_rows.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReduceRowsParams {
    pub rows: u32,
    pub chunks: u32,
    pub in_off: u32,
    pub out_off: u32,
    pub scale: f32,
    pub accumulate: u32,
}

/// `dst[out_off + r] = scale * Σ_c part[in_off + r * chunks + c]` (plus the
/// old value when `accumulate`) for `r < rows`.
pub struct ReduceRows<'a> {
    pub part: &'a Arc<GpuBuffer>,
    pub in_off: usize,
    pub rows: usize,
    pub chunks: usize,
    pub dst: &'a Arc<GpuBuffer>,
    pub out_off: usize,
    pub scale: f32,
    pub accumulate: bool,
}

impl<'a> ReduceRows<'a> {
    /// The plain sums of a `[rows, chunks]` matrix at the start of `part`
    /// into `dst` from `out_off` on (overwritten).
    pub fn sums(part: &'a Arc<GpuBuffer>, rows: usize, chunks: usize, dst: &'a Arc<GpuBuffer>, out_off: usize) -> Self {
        ReduceRows {
            part,
            in_off: 0,
            rows,
            chunks,
            dst,
            out_off,
            scale: 1.0,
            accumulate: false,
        }
    }

    /// `dst[i] (+)= part[i]` for `i < n` (from offset 0; added when
    /// `accumulate`): a deterministic element-wise sum, e.g. of the gradients
    /// of two calls of a layer that each backward overwrites.
    pub fn add(part: &'a Arc<GpuBuffer>, n: usize, dst: &'a Arc<GpuBuffer>, accumulate: bool) -> Self {
        ReduceRows {
            accumulate,
            ..Self::sums(part, n, 1, dst, 0)
        }
    }

    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, label: &'static str) {
        let p = ReduceRowsParams {
            rows: word(self.rows),
            chunks: word(self.chunks),
            in_off: word(self.in_off),
            out_off: word(self.out_off),
            scale: self.scale,
            accumulate: self.accumulate as u32,
        };
        list.push(
            label,
            KernelSpec::new(Shader::ReduceRows),
            vec![uniform(gpu, &p), self.part.into(), self.dst.into()],
            self.rows,
            (self.rows * self.chunks) as u64,
        );
    }
}

/// CPU twin of [`ReduceRows`] (same order of additions).
pub fn reduce_rows_cpu(part: &[f32], rows: usize, chunks: usize, scale: f32) -> Vec<f32> {
    (0..rows)
        .map(|r| {
            let mut acc = 0f32;
            for c in 0..chunks {
                acc += part[r * chunks + c];
            }
            acc * scale
        })
        .collect()
}

/// `struct P` of fill.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FillParams {
    pub n: u32,
    pub off: u32,
    pub value: f32,
}

/// Records `dst[off..off + n] = value`.
pub fn record_fill(gpu: &Gpu, list: &mut CommandList, label: &'static str, dst: &Arc<GpuBuffer>, off: usize, n: usize, value: f32) {
    let p = FillParams {
        n: word(n),
        off: word(off),
        value,
    };
    list.push(label, KernelSpec::new(Shader::Fill), vec![uniform(gpu, &p), dst.into()], n, 0);
}
