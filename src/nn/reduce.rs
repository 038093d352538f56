//! Deterministic reductions and fills shared by the training kernels.
//!
//! No float atomics: a reduction is a kernel that writes partial sums into a
//! `[rows, chunks]` matrix, each over a fixed range in a fixed order, then
//! [`record_reduce_rows`] adds each row up in chunk order. Same inputs, same
//! bits, on every run and every device.

use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::Params;

/// Records `dst[out_off + r] = scale * Σ_c part[in_off + r * chunks + c]`
/// (plus the old value when `accumulate`) for `r < rows`.
#[allow(clippy::too_many_arguments)]
pub fn record_reduce_rows(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    part: &Arc<GpuBuffer>,
    in_off: usize,
    rows: usize,
    chunks: usize,
    dst: &Arc<GpuBuffer>,
    out_off: usize,
    scale: f32,
    accumulate: bool,
) {
    let p = Params::new().u(rows).u(chunks).u(in_off).u(out_off).f(scale).u(accumulate as usize);
    list.push(
        label,
        KernelSpec::new(Shader::ReduceRows),
        vec![p.upload(gpu), part.into(), dst.into()],
        rows,
        (rows * chunks) as u64,
    );
}

/// CPU twin of [`record_reduce_rows`] (same order of additions).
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

/// Records `dst[off..off + n] = value`.
pub fn record_fill(gpu: &Gpu, list: &mut CommandList, label: &'static str, dst: &Arc<GpuBuffer>, off: usize, n: usize, value: f32) {
    let p = Params::new().u(n).u(off).f(value);
    list.push(label, KernelSpec::new(Shader::Fill), vec![p.upload(gpu), dst.into()], n, 0);
}
