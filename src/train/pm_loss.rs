//! The PatchMatch depth terms of the whole-network loss (SPEC 7.1, issue 19),
//! forward and gradient on the GPU, with a CPU twin.
//!
//! The whole network's loss is `w_depth · (Σ_{s,t} SL1(D_{s,t}, GT_s) + L_d) +
//! L_s + L_e + L_b`: one smooth-L1 mean for each of the five PatchMatch
//! outputs (stage 3 iterations 1 and 2, stage 2 iterations 1 and 2, stage 1),
//! each over its stage's valid set `Ω_s = {mask_s > 0.5}` and ground truth, and
//! the head's terms ([`crate::train::loss`]). This module records the five
//! means into a terms buffer and writes each output's gradient
//! `w_depth · SL1'(D - GT) / |Ω_s|` (0 outside Ω_s, and where `|Ω_s| = 0`);
//! [`whole_loss`] adds them to the head's total.
//!
//! GPU: `pm_depth_loss_partials` (chunks of [`LOSS_CHUNK`] pixels in order),
//! `reduce_rows`, `pm_depth_loss_grad`: fixed summation order, no atomics.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::{Fmap, uniform, uniform_blocks, word};
use crate::nn::mixture::Real;
use crate::nn::reduce::ReduceRows;
use crate::train::loss::{LOSS_CHUNK, LossConfig, LossTerms, smooth_l1, smooth_l1_grad};

uniform_blocks! {
    /// `struct P` of shaders/shared/pm_depth_loss.wgsl.
    PmDepthLossParams {
        n: u32, hw: u32, chunk: u32, nchunks: u32,
        d_off: u32, d_bs: u32, gt_off: u32, gt_bs: u32,
        mask_off: u32, mask_bs: u32, dd_off: u32, dd_bs: u32,
        term: u32, pad0: u32, beta: f32, weight: f32,
    }
}

/// One PatchMatch output and its stage's ground truth: `depth`, `gt`, `mask`
/// and the gradient `ddepth` (overwritten) are `[B, 1, h, w]` maps (views
/// into larger buffers allowed); `ddepth` has a buffer of its own.
pub struct StageDepth<'a> {
    pub depth: &'a Fmap,
    pub gt: &'a Fmap,
    pub mask: &'a Fmap,
    pub ddepth: &'a Fmap,
}

fn check(k: usize, o: &StageDepth) -> Result<()> {
    let d = o.depth;
    let shape = (d.b, 1, d.h, d.w);
    for (name, m) in [("depth", d), ("gt", o.gt), ("mask", o.mask), ("ddepth", o.ddepth)] {
        if (m.b, m.c, m.h, m.w) != shape || m.b * m.h * m.w == 0 {
            return Err(Error::Invalid(format!(
                "PatchMatch depth loss, output {k}: {name} is [{}, {}, {}, {}], expected [{}, 1, {}, {}] (non-empty)",
                m.b, m.c, m.h, m.w, d.b, d.h, d.w
            )));
        }
    }
    if [d, o.gt, o.mask].iter().any(|m| Arc::ptr_eq(&m.buf, &o.ddepth.buf)) {
        return Err(Error::Invalid(format!(
            "PatchMatch depth loss, output {k}: ddepth shares a buffer with an input"
        )));
    }
    Ok(())
}

fn params(cfg: &LossConfig, o: &StageDepth, term: usize, nchunks: usize) -> PmDepthLossParams {
    let u = word;
    let d = o.depth;
    PmDepthLossParams {
        n: u(d.b * d.plane()),
        hw: u(d.plane()),
        chunk: u(LOSS_CHUNK),
        nchunks: u(nchunks),
        d_off: u(d.offset),
        d_bs: u(d.bstride),
        gt_off: u(o.gt.offset),
        gt_bs: u(o.gt.bstride),
        mask_off: u(o.mask.offset),
        mask_bs: u(o.mask.bstride),
        dd_off: u(o.ddepth.offset),
        dd_bs: u(o.ddepth.bstride),
        term: u(term),
        pad0: 0,
        beta: cfg.huber_beta,
        weight: cfg.w_depth,
    }
}

/// Records the depth terms of `outputs`: `terms[k]` receives output k's mean
/// smooth-L1 over its valid pixels and `outputs[k].ddepth` its gradient with
/// the weight `cfg.w_depth`. Scratch buffers live as long as the list.
pub fn record_pm_depth_loss(
    gpu: &Gpu,
    list: &mut CommandList,
    cfg: &LossConfig,
    outputs: &[StageDepth],
    terms: &Arc<GpuBuffer>,
) -> Result<()> {
    if terms.size < 4 * outputs.len() as u64 {
        return Err(Error::Invalid(format!(
            "PatchMatch depth loss: the terms buffer holds {} bytes, {} outputs need {}",
            terms.size,
            outputs.len(),
            4 * outputs.len()
        )));
    }
    for (k, o) in outputs.iter().enumerate() {
        check(k, o)?;
        let n = o.depth.b * o.depth.plane();
        let nchunks = n.div_ceil(LOSS_CHUNK);
        let (part, sums) = (gpu.buffer((2 * nchunks * 4) as u64), gpu.buffer(8));
        let p = uniform(gpu, &params(cfg, o, k, nchunks));
        let maps = [o.depth.binding(), o.gt.binding(), o.mask.binding()];
        let mut b = vec![p.clone()];
        b.extend(maps.iter().cloned());
        b.push((&part).into());
        list.push("pm depth loss", KernelSpec::new(Shader::PmDepthLossPartials), b, nchunks, 0);
        ReduceRows::sums(&part, 2, nchunks, &sums, 0).record(gpu, list, "pm depth loss");
        let mut b = vec![p];
        b.extend(maps);
        b.extend([(&sums).into(), terms.into(), o.ddepth.binding()]);
        list.push("pm depth loss", KernelSpec::new(Shader::PmDepthLossGrad), b, n, 0);
    }
    Ok(())
}

/// CPU twin of one output's term: `(mean smooth-L1 over the valid pixels,
/// d (weight · mean) / d depth)`, sums in the GPU's order (chunks of
/// [`LOSS_CHUNK`] pixels, then the chunks). Flat `[B, h, w]` slices.
pub fn pm_depth_loss_cpu<T: Real>(beta: T, weight: T, depth: &[T], gt: &[T], mask: &[T]) -> (T, Vec<T>) {
    assert!(
        gt.len() == depth.len() && mask.len() == depth.len(),
        "pm_depth_loss_cpu: slices of different lengths"
    );
    let valid = |q: usize| mask[q] > T::of(0.5);
    let (mut count, mut sum) = (T::of(0.0), T::of(0.0));
    for c0 in (0..depth.len()).step_by(LOSS_CHUNK) {
        let (mut cc, mut cs) = (T::of(0.0), T::of(0.0));
        for q in (c0..(c0 + LOSS_CHUNK).min(depth.len())).filter(|&q| valid(q)) {
            cc += T::of(1.0);
            cs += smooth_l1(depth[q] - gt[q], beta);
        }
        count += cc;
        sum += cs;
    }
    let inv = if count > T::of(0.0) { T::of(1.0) / count } else { T::of(0.0) };
    let grad = (0..depth.len())
        .map(|q| {
            if valid(q) {
                weight * smooth_l1_grad(depth[q] - gt[q], beta) * inv
            } else {
                T::of(0.0)
            }
        })
        .collect();
    (sum * inv, grad)
}

/// The whole network's loss from the head's terms and the PatchMatch means:
/// `(total, depth terms)` with depth terms `= L_d + Σ pm` (the reference prints
/// both) and `total = head total + w_depth · Σ pm`.
pub fn whole_loss(cfg: &LossConfig, head: &LossTerms, pm: &[f32]) -> (f32, f32) {
    let s: f32 = pm.iter().sum();
    (head.total + cfg.w_depth * s, head.depth + s)
}
