//! BatchNorm2d in training mode (batch statistics), optionally followed by a
//! fused ReLU, and its backward pass, with the arithmetic of PyTorch's CPU
//! kernels (SPEC 4.2, 7).
//!
//! Forward, per channel over its `n = B * H * W` elements: `mean = Σx / n`,
//! `var = Σ(x - mean)² / n` (biased, a second pass over x),
//! `invstd = 1 / sqrt(var + 1e-5)`, then `y = x * α + (β - mean * α)` with
//! `α = invstd * γ` (PyTorch's transform; both products are fused
//! multiply-adds in PyTorch's CPU build and `fma` in the kernel, which
//! lavapipe evaluates unfused). Backward, with `g = dy * (y > 0)` after a
//! ReLU, else `g = dy`: `dβ = Σg`, `dγ = invstd * Σ(x - mean) g` and
//! `dx = (g - dβ / n - (x - mean) * k) * invstd * γ` with
//! `k = Σ(x - mean) g * invstd² / n` -- the same as `x̂ = (x - mean) invstd`,
//! `dγ = Σ g x̂`, `dx = (g - dβ/n - x̂ dγ/n) invstd γ`, in PyTorch's order of
//! operations.
//!
//! Every sum is deterministic: partial sums over fixed chunks of [`CHUNK`]
//! elements of one plane (chunk k of P takes the elements k, k + P, k + 2P,
//! ..., so that neighbouring invocations read neighbouring elements) go into
//! a `[rows, chunks]` matrix that [`ReduceRows`] adds up in chunk
//! order. The GPU adds in f32, the CPU twins in f64 (as PyTorch's CPU kernel
//! does for the statistics), so the two differ by rounding only.

use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::{Fmap, HostMap, ParamSlice, ViewWords, uniform, word};
use crate::nn::reduce::ReduceRows;

/// BatchNorm's epsilon (PyTorch's default).
pub const BN_EPS: f32 = 1e-5;
/// Running-statistics momentum (PyTorch's default).
pub const BN_MOMENTUM: f32 = 0.1;
/// Elements of one plane per partial sum. 256 gives [4, 8, 256, 320] maps
/// 10,240 partial sums (1,280 per channel) and [4, 128, 32, 40] maps 2,560.
pub const CHUNK: usize = 256;
/// Elements per invocation of the element-wise kernels (`V` in
/// `batchnorm_train.wgsl` and `batchnorm_bwd.wgsl`).
const PER_INVOCATION: usize = 8;

// Layout of the forward statistics buffer, in multiples of C: mean, invstd,
// alpha, shift, then the two sums.
const SUM: usize = 4;
const VAR_SUM: usize = 5;
const STATS_LEN: usize = 6;
// Layout of the backward scratch buffer: five coefficients, then Σg and Σ(x - mean) g.
const BWD_SUMS: usize = 5;
const BWD_LEN: usize = 7;

/// Per-channel batch statistics on the device: mean [C] then invstd [C] (one buffer).
/// After them the buffer holds the kernel's α [C], shift [C], Σx [C] and
/// Σ(x - mean)² [C].
pub struct BnStats {
    pub buf: Arc<GpuBuffer>,
    pub c: usize,
}

impl BnStats {
    /// Reads (mean, invstd) back (waits for the device).
    pub fn read(&self, gpu: &Gpu) -> crate::Result<(Vec<f32>, Vec<f32>)> {
        let v = gpu.read_range(&self.buf, 0, 2 * self.c)?;
        Ok((v[..self.c].to_vec(), v[self.c..].to_vec()))
    }
}

/// The learnable affine parameters and the running statistics of one layer,
/// each `C` long (usually ranges of the model's flat parameter buffer).
pub struct BnParams {
    pub gamma: ParamSlice,
    pub beta: ParamSlice,
    pub running_mean: ParamSlice,
    pub running_var: ParamSlice,
}

impl BnParams {
    fn check(&self, c: usize) {
        for (name, s) in [
            ("gamma", &self.gamma),
            ("beta", &self.beta),
            ("running_mean", &self.running_mean),
            ("running_var", &self.running_var),
        ] {
            assert_eq!(s.len, c, "batchnorm: {name} has {} elements for {c} channels", s.len);
            check_slice(s, name);
        }
    }
}

fn check_slice(s: &ParamSlice, name: &str) {
    assert!(
        ((s.offset + s.len) * 4) as u64 <= s.buf.size,
        "batchnorm: {name} range ends past its buffer"
    );
}

fn check_view(f: &Fmap, name: &str) {
    assert!(f.b > 0 && f.c > 0 && f.plane() > 0, "batchnorm: {name} is empty");
    assert!(
        f.bstride >= f.c * f.plane(),
        "batchnorm: {name} batch stride {} below C*H*W",
        f.bstride
    );
    let end = f.offset + (f.b - 1) * f.bstride + f.c * f.plane();
    assert!((end * 4) as u64 <= f.buf.size, "batchnorm: {name} view ends past its buffer");
}

fn check_same_shape(a: &Fmap, b: &Fmap, what: &str) {
    let (sa, sb) = ([a.b, a.c, a.h, a.w], [b.b, b.c, b.h, b.w]);
    assert!(sa == sb, "batchnorm: {what}: shapes {sa:?} and {sb:?} differ");
}

/// How a channel's elements are split into partial sums.
struct Chunks {
    /// Elements per chunk (`CHUNK`, or the plane when smaller).
    len: usize,
    /// Chunks per plane.
    per_plane: usize,
    /// Chunks per channel (`B * per_plane`): the columns of the partial-sum matrix.
    per_channel: usize,
}

fn chunks(b: usize, hw: usize) -> Chunks {
    let len = CHUNK.min(hw);
    let per_plane = hw.div_ceil(len);
    Chunks {
        len,
        per_plane,
        per_channel: b * per_plane,
    }
}

/// The first three words of the element-wise and reduction kernels' `struct P`:
/// channels, batch items and elements per plane of the map `x`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MapDims {
    pub c: u32,
    pub b: u32,
    pub hw: u32,
}

impl MapDims {
    fn of(x: &Fmap) -> Self {
        MapDims {
            c: word(x.c),
            b: word(x.b),
            hw: word(x.plane()),
        }
    }
}

/// The uniform block of all six BatchNorm kernels (`struct P` of
/// shaders/shared/bn_params.wgsl): one description of a layer's call, made
/// once for its forward ([`BnBlock::forward`]) and once for its backward
/// ([`BnBlock::backward`]); each kernel reads the fields it needs.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BnBlock {
    pub dims: MapDims,
    /// Elements per channel (b * hw).
    pub n: u32,
    /// Invocations per plane of the element-wise kernels: ceil(hw / V).
    pub groups: u32,
    /// Elements per partial sum.
    pub chunk: u32,
    /// Partial sums (chunks) per plane.
    pub cpp: u32,
    pub x: ViewWords,
    pub y: ViewWords,
    pub dy: ViewWords,
    pub dx: ViewWords,
    pub relu: u32,
    /// batchnorm_stats: 0 sums x, 1 sums (x - mean)².
    pub pass: u32,
    /// Where the channel sums of pass 0 are in `stats`.
    pub sum_off: u32,
    pub gamma_off: u32,
    pub beta_off: u32,
    pub rmean_off: u32,
    pub rvar_off: u32,
    /// The running statistics are updated.
    pub update: u32,
    pub dgamma_off: u32,
    pub dbeta_off: u32,
    pub momentum: f32,
    /// 1 - momentum.
    pub keep: f32,
    pub eps: f32,
}

impl BnBlock {
    /// The fields forward and backward share: the map x, its partial sums, the layer.
    fn layer(x: &Fmap, p: &BnParams, relu: bool) -> Self {
        let ch = chunks(x.b, x.plane());
        BnBlock {
            dims: MapDims::of(x),
            n: word(x.b * x.plane()),
            groups: word(x.plane().div_ceil(PER_INVOCATION)),
            chunk: word(ch.len),
            cpp: word(ch.per_plane),
            x: ViewWords::of(x),
            relu: relu as u32,
            gamma_off: word(p.gamma.offset),
            beta_off: word(p.beta.offset),
            rmean_off: word(p.running_mean.offset),
            rvar_off: word(p.running_var.offset),
            momentum: BN_MOMENTUM,
            keep: 1.0 - BN_MOMENTUM,
            eps: BN_EPS,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    /// The block of [`record_bn_forward`].
    pub fn forward(f: &BnForward) -> Self {
        BnBlock {
            y: ViewWords::of(f.y),
            sum_off: word(SUM * f.x.c),
            update: f.update_running as u32,
            ..Self::layer(f.x, f.params, f.relu)
        }
    }

    /// The block of [`record_bn_backward_pass`].
    pub fn backward(bw: &BnBackward) -> Self {
        BnBlock {
            y: ViewWords::of(bw.y),
            dy: ViewWords::of(bw.dy),
            dx: ViewWords::of(bw.dx),
            dgamma_off: word(bw.dgamma.offset),
            dbeta_off: word(bw.dbeta.offset),
            ..Self::layer(bw.x, bw.params, bw.relu)
        }
    }
}

/// A train-mode forward: `y = bn(x)` (then ReLU when `relu`), the running
/// statistics updated when `update_running`. `x` and `y` may be channel
/// ranges of larger buffers; `y` must not overlap `x`.
pub struct BnForward<'a> {
    pub x: &'a Fmap,
    pub params: &'a BnParams,
    pub update_running: bool,
    pub relu: bool,
    pub y: &'a Fmap,
}

/// A backward pass: `dx` from `dy` (w.r.t. the post-ReLU output `y` when
/// `relu`), `dgamma` and `dbeta` overwritten. `stats` must come from the
/// forward of the same `x` (and `y` is its output, read only when `relu`).
/// All maps may be channel ranges of larger buffers; `dx` must not overlap
/// `x`, `y` or `dy`.
pub struct BnBackward<'a> {
    pub x: &'a Fmap,
    pub y: &'a Fmap,
    pub dy: &'a Fmap,
    pub params: &'a BnParams,
    pub stats: &'a BnStats,
    pub relu: bool,
    pub dx: &'a Fmap,
    pub dgamma: &'a ParamSlice,
    pub dbeta: &'a ParamSlice,
}

/// Records [`BnForward`]; the returned statistics feed [`record_bn_backward_pass`].
pub fn record_bn_forward(gpu: &Gpu, list: &mut CommandList, label: &'static str, f: &BnForward) -> BnStats {
    let (x, y) = (f.x, f.y);
    check_view(x, "x");
    check_view(y, "y");
    check_same_shape(x, y, "x and y");
    let n = x.b * x.plane();
    assert!(n > 1, "batchnorm: training needs more than one value per channel (got {n})");
    f.params.check(x.c);
    let block = BnBlock::forward(f);
    let stats = gpu.buffer((STATS_LEN * x.c * 4) as u64);
    record_sums(gpu, list, label, (x, &block), &stats);
    let p = f.params;
    let bindings = vec![
        uniform(gpu, &block),
        (&stats).into(),
        p.gamma.binding(),
        p.beta.binding(),
        p.running_mean.binding(),
        p.running_var.binding(),
    ];
    list.push(label, KernelSpec::new(Shader::BatchnormFinalize), bindings, x.c, 0);
    let bindings = vec![uniform(gpu, &block), x.binding(), (&stats).into(), y.binding()];
    let invocations = x.b * x.c * block.groups as usize;
    let spec = KernelSpec::new(Shader::BatchnormTrain);
    list.push(label, spec, bindings, invocations, x.len() as u64);
    BnStats { buf: stats, c: x.c }
}

/// Σx, then Σ(x - mean)², per channel into `stats` (two passes over x).
fn record_sums(gpu: &Gpu, list: &mut CommandList, label: &'static str, (x, block): (&Fmap, &BnBlock), stats: &Arc<GpuBuffer>) {
    let (c, ch) = (x.c, chunks(x.b, x.plane()));
    let part = gpu.buffer((c * ch.per_channel * 4) as u64);
    for (pass, dst) in [(0, SUM), (1, VAR_SUM)] {
        let prm = BnBlock { pass, ..*block };
        let bindings = vec![uniform(gpu, &prm), x.binding(), stats.into(), (&part).into()];
        let invocations = c * ch.per_channel;
        let spec = KernelSpec::new(Shader::BatchnormStats);
        list.push(label, spec, bindings, invocations, x.len() as u64);
        ReduceRows::sums(&part, c, ch.per_channel, stats, dst * c).record(gpu, list, label);
    }
}

/// Records [`BnBackward`].
pub fn record_bn_backward_pass(gpu: &Gpu, list: &mut CommandList, label: &'static str, bw: &BnBackward) {
    let BnBackward { x, y, dy, dx, .. } = *bw;
    for (f, name) in [(x, "x"), (y, "y"), (dy, "dy"), (dx, "dx")] {
        check_view(f, name);
        check_same_shape(x, f, &format!("x and {name}"));
    }
    let c = x.c;
    assert_eq!(
        bw.stats.c, c,
        "batchnorm: statistics of {} channels for a {c}-channel map",
        bw.stats.c
    );
    bw.params.check(c);
    for (s, name) in [(bw.dgamma, "dgamma"), (bw.dbeta, "dbeta")] {
        assert_eq!(s.len, c, "batchnorm: {name} has {} elements for {c} channels", s.len);
        check_slice(s, name);
    }
    let block = BnBlock::backward(bw);
    let coef = gpu.buffer((BWD_LEN * c * 4) as u64);
    record_grad_sums(gpu, list, label, (bw, &block), &coef);
    let bindings = vec![
        uniform(gpu, &block),
        (&bw.stats.buf).into(),
        bw.params.gamma.binding(),
        (&coef).into(),
        bw.dgamma.binding(),
        bw.dbeta.binding(),
    ];
    list.push(label, KernelSpec::new(Shader::BatchnormBwdFinalize), bindings, c, 0);
    let bindings = vec![
        uniform(gpu, &block),
        x.binding(),
        y.binding(),
        dy.binding(),
        (&coef).into(),
        dx.binding(),
    ];
    let invocations = x.b * c * block.groups as usize;
    list.push(label, KernelSpec::new(Shader::BatchnormBwd), bindings, invocations, x.len() as u64);
}

/// Σg and Σ(x - mean) g per channel into `coef[5C .. 7C]`.
fn record_grad_sums(gpu: &Gpu, list: &mut CommandList, label: &'static str, (bw, block): (&BnBackward, &BnBlock), coef: &Arc<GpuBuffer>) {
    let BnBackward { x, y, dy, .. } = *bw;
    let (c, ch) = (x.c, chunks(x.b, x.plane()));
    let part = gpu.buffer((2 * c * ch.per_channel * 4) as u64);
    let bindings = vec![
        uniform(gpu, block),
        x.binding(),
        y.binding(),
        dy.binding(),
        (&bw.stats.buf).into(),
        (&part).into(),
    ];
    let invocations = c * ch.per_channel;
    let spec = KernelSpec::new(Shader::BatchnormBwdReduce);
    list.push(label, spec, bindings, invocations, x.len() as u64);
    ReduceRows::sums(&part, 2 * c, ch.per_channel, coef, BWD_SUMS * c).record(gpu, list, label);
}

// ---- CPU twins (dense [B, C, H, W]) -----------------------------------------

fn check_dense(x: &[f32], b: usize, c: usize, h: usize, w: usize, gamma: &[f32]) {
    assert_eq!(x.len(), b * c * h * w, "batchnorm cpu: data does not match [{b}, {c}, {h}, {w}]");
    assert_eq!(gamma.len(), c, "batchnorm cpu: {} parameters for {c} channels", gamma.len());
    assert!(b * h * w > 1, "batchnorm cpu: training needs more than one value per channel");
}

/// The elements of channel `ch` of a dense `[B, C, H, W]` array, in (item, plane) order.
fn channel(b: usize, c: usize, hw: usize, ch: usize) -> impl Iterator<Item = usize> {
    (0..b).flat_map(move |i| (i * c + ch) * hw..(i * c + ch + 1) * hw)
}

/// PyTorch's batch statistics of one channel: (mean, biased var, invstd).
/// Sums in f64 as PyTorch's CPU kernel does; `x - mean` and its square in f32.
fn channel_stats(x: &[f32], b: usize, c: usize, hw: usize, ch: usize) -> (f32, f32, f32) {
    let n = (b * hw) as f64;
    let sum: f64 = channel(b, c, hw, ch).map(|k| x[k] as f64).sum();
    let mean = (sum / n) as f32;
    let var_sum: f64 = channel(b, c, hw, ch)
        .map(|k| {
            let d = x[k] - mean;
            (d * d) as f64
        })
        .sum();
    let var = var_sum as f32 as f64 / n;
    (mean, var as f32, (1.0 / (var + BN_EPS as f64).sqrt()) as f32)
}

/// CPU twin of [`record_bn_forward`]: (y, mean, biased var).
pub fn bn_forward_cpu(
    map: HostMap,
    gamma: &[f32],
    beta: &[f32],
    relu: bool,
) -> (Vec<f32> /* y */, Vec<f32> /* mean */, Vec<f32> /* biased var */) {
    let HostMap { data: x, b, c, h, w } = map;
    check_dense(x, b, c, h, w, gamma);
    assert_eq!(beta.len(), c, "batchnorm cpu: beta has {} elements for {c} channels", beta.len());
    let hw = h * w;
    let mut y = vec![0f32; x.len()];
    let (mut means, mut vars) = (vec![0f32; c], vec![0f32; c]);
    for ch in 0..c {
        let (mean, var, invstd) = channel_stats(x, b, c, hw, ch);
        let alpha = invstd * gamma[ch];
        let shift = (-mean).mul_add(alpha, beta[ch]);
        for k in channel(b, c, hw, ch) {
            let v = x[k].mul_add(alpha, shift);
            y[k] = if relu { v.max(0.0) } else { v };
        }
        means[ch] = mean;
        vars[ch] = var;
    }
    (y, means, vars)
}

/// CPU twin of the running update: `running_mean = (1 - m) running_mean + m mean`,
/// `running_var = (1 - m) running_var + m var n / (n - 1)` (in f64, as PyTorch).
pub fn bn_running_update_cpu(running_mean: &mut [f32], running_var: &mut [f32], mean: &[f32], var: &[f32], n: usize, momentum: f32) {
    assert!(n > 1, "batchnorm cpu: running variance needs n > 1");
    let c = running_mean.len();
    assert!(
        running_var.len() == c && mean.len() == c && var.len() == c,
        "batchnorm cpu: running statistics of different lengths"
    );
    // PyTorch's momentum is a Python float: take the decimal the f32 was written as (0.1, not 0.1f32)
    let m: f64 = momentum.to_string().parse().expect("an f32 prints as a decimal");
    for ch in 0..c {
        let unbiased = var[ch] as f64 * n as f64 / (n - 1) as f64;
        running_mean[ch] = (m * mean[ch] as f64 + (1.0 - m) * running_mean[ch] as f64) as f32;
        running_var[ch] = (m * unbiased + (1.0 - m) * running_var[ch] as f64) as f32;
    }
}

/// CPU twin of [`record_bn_backward_pass`]: (dx, dγ, dβ). The statistics are
/// recomputed from `x`; `y` (the forward output, as dense as `x`) is read
/// only when `relu`.
pub fn bn_backward_cpu_map(
    map: HostMap,
    y: &[f32],
    dy: &[f32],
    gamma: &[f32],
    relu: bool,
) -> (Vec<f32> /* dx */, Vec<f32> /* dgamma */, Vec<f32> /* dbeta */) {
    let HostMap { data: x, b, c, h, w } = map;
    check_dense(x, b, c, h, w, gamma);
    assert!(
        y.len() == x.len() && dy.len() == x.len(),
        "batchnorm cpu: x, y and dy differ in length"
    );
    let (hw, nf) = (h * w, (b * h * w) as f32);
    let g = |k: usize| if relu && y[k] <= 0.0 { 0.0 } else { dy[k] };
    let mut dx = vec![0f32; x.len()];
    let (mut dgamma, mut dbeta) = (vec![0f32; c], vec![0f32; c]);
    for ch in 0..c {
        let (mean, _, invstd) = channel_stats(x, b, c, hw, ch);
        let sum = channel(b, c, hw, ch).map(|k| g(k) as f64).sum::<f64>() as f32;
        let dotp = channel(b, c, hw, ch).map(|k| ((x[k] - mean) * g(k)) as f64).sum::<f64>() as f32;
        let k_x = dotp * invstd * invstd / nf;
        let grad_mean = sum / nf;
        for k in channel(b, c, hw, ch) {
            dx[k] = (g(k) - grad_mean - (x[k] - mean) * k_x) * invstd * gamma[ch];
        }
        dgamma[ch] = dotp * invstd;
        dbeta[ch] = sum;
    }
    (dx, dgamma, dbeta)
}
