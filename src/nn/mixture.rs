//! The DDL-MVS head's mixture output activations for training (SPEC 4.2),
//! batched, forward and backward, with their CPU twins.
//!
//! Forward: `Z [B, 6, H, W]` (the head's last 1x1 conv), `Dn [B, 1, ⌈H/2⌉, ⌈W/2⌉]`
//! (normalised stage-1 depth; `⌈·⌉` only matters for odd test sizes, the
//! network's sizes are even) and a storage buffer `range` of `(dmin, R = dmax - dmin)`
//! per batch item give `out [B, 8, H, W]` in the channel order of [`ch`]:
//!
//! ```text
//! mu_k = tanh(Z_k)   sigma_k = clamp(sigmoid(Z_{2+k}), 0.01, 1) * R   pi0 = sigmoid(Z4)   edge = sigmoid(Z5)
//! U = up2_nearest(Dn)   Mu_k = (U + mu_k) * R + dmin
//! mode = 1 where pi0 / sigma0 > (1 - pi0) / sigma1 (strict: a tie chooses mode 1, mode = 0)
//! depth = mode ? Mu0 : Mu1
//! ```
//!
//! Backward: `dout [B, 7, H, W]` (d loss / d out channels 0..6) to `dZ [B, 6, H, W]`.
//! The reference (`train.grad_output.*` of the DDL-MVS training step) keeps the
//! refined depth D0 a tensor of its own: its `mu0`/`mu1` gradients hold only the
//! bimodal term, and the depth gradient is separate. So `dout`'s depth channel
//! carries the depth-loss and smoothness parts and this backward routes it into
//! the chosen mode's `Mu` (no gradient through the mode selection itself). The
//! sigma clamp passes the gradient where `0.01 <= sigmoid <= 1` (PyTorch's
//! clamp backward, bounds included); `Dn` gets no gradient.

use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};
use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::{Fmap, ViewWords, uniform, word};

/// Channel indices of the mixture output `[B, 8, H, W]`; `dout` uses 0..7.
pub mod ch {
    /// Refined depth D0 (the chosen mode's centre).
    pub const DEPTH: usize = 0;
    /// Metric centre of mode 0.
    pub const MU0: usize = 1;
    pub const MU1: usize = 2;
    /// Metric scale of mode 0.
    pub const SIGMA0: usize = 3;
    pub const SIGMA1: usize = 4;
    /// Weight of mode 0.
    pub const PI0: usize = 5;
    /// Depth-discontinuity probability.
    pub const EDGE: usize = 6;
    /// 1 where mode 0 was chosen, else 0 (no gradient).
    pub const MODE: usize = 7;
    /// Channels of the output.
    pub const OUT: usize = 8;
    /// Channels of its gradient (all but the mode).
    pub const GRAD: usize = 7;
    /// Channels of Z.
    pub const Z: usize = 6;
}

/// Lower clamp of the sigma sigmoid (SPEC 11: applied before the factor R).
pub const SIGMA_MIN: f32 = 0.01;

/// The float arithmetic the CPU twins need, so that one implementation runs
/// in f32 (the twins of the kernels) and in f64 (finite-difference checks).
pub trait Real:
    Copy + PartialOrd + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + Neg<Output = Self> + AddAssign
{
    fn of(v: f32) -> Self;
    fn to_f32(self) -> f32;
    /// From f64, rounded (what an f32 twin keeps of an f64 sum).
    fn of_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn tanh(self) -> Self;
    fn abs(self) -> Self;
    /// -1, 0 or 1 (0 at 0, as PyTorch's `sign` and WGSL's `sign`).
    fn sign(self) -> Self;
    fn floor(self) -> Self;
    fn sqrt(self) -> Self;
}

macro_rules! impl_real {
    ($t:ty; $($unary:ident),*) => {
        impl Real for $t {
            fn of(v: f32) -> Self {
                v as $t
            }
            fn to_f32(self) -> f32 {
                self as f32
            }
            fn of_f64(v: f64) -> Self {
                v as $t
            }
            fn to_f64(self) -> f64 {
                self as f64
            }
            $(
                fn $unary(self) -> Self {
                    <$t>::$unary(self)
                }
            )*
            fn sign(self) -> Self {
                if self > 0.0 {
                    1.0
                } else if self < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            }
        }
    };
}
impl_real!(f32; exp, ln, tanh, abs, floor, sqrt);
impl_real!(f64; exp, ln, tanh, abs, floor, sqrt);

fn sigmoid<T: Real>(x: T) -> T {
    T::of(1.0) / (T::of(1.0) + (-x).exp())
}

/// `sigmoid(x)` clamped to `[SIGMA_MIN, 1]`, and whether the clamp passes the gradient.
fn sigma_unit<T: Real>(x: T) -> (T, bool) {
    let s = sigmoid(x);
    let (lo, hi) = (T::of(SIGMA_MIN), T::of(1.0));
    let v = if s < lo {
        lo
    } else if s > hi {
        hi
    } else {
        s
    };
    (v, s >= lo && s <= hi)
}

fn check_z_out(what: &str, z: &Fmap, out: &Fmap) {
    assert!(!z.is_empty(), "{what}: empty Z");
    assert_eq!(z.c, ch::Z, "{what}: Z must have 6 channels, has {}", z.c);
    assert_eq!(out.c, ch::OUT, "{what}: the mixture output must have 8 channels, has {}", out.c);
    assert!(
        (out.b, out.h, out.w) == (z.b, z.h, z.w),
        "{what}: Z is [{}, 6, {}, {}] but the output [{}, 8, {}, {}]",
        z.b,
        z.h,
        z.w,
        out.b,
        out.h,
        out.w
    );
}

/// A kernel must not read and write the same buffer (wgpu refuses the dispatch).
fn check_distinct(what: &str, written: &Fmap, read: &[&Arc<GpuBuffer>]) {
    assert!(
        !read.iter().any(|b| Arc::ptr_eq(b, &written.buf)),
        "{what}: the output must not share a buffer with an input"
    );
}

fn check_range(what: &str, range: &GpuBuffer, b: usize) {
    assert!(
        range.size >= (8 * b) as u64,
        "{what}: the range buffer holds {} bytes, {b} items need (dmin, R) each ({} bytes)",
        range.size,
        8 * b
    );
}

/// `struct P` of ddl_output_train.wgsl (n = B * H * W; the Dn plane dh x dw).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct OutputTrainParams {
    pub n: u32,
    pub h: u32,
    pub w: u32,
    pub dh: u32,
    pub dw: u32,
    pub z: ViewWords,
    pub dn: ViewWords,
    pub out: ViewWords,
}

/// `struct P` of ddl_output_bwd.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct OutputBwdParams {
    pub n: u32,
    pub h: u32,
    pub w: u32,
    pub z: ViewWords,
    pub out: ViewWords,
    pub dout: ViewWords,
    pub dz: ViewWords,
}

/// Records the training forward of the output activations: `out [B, 8, H, W]`
/// from `z [B, 6, H, W]`, `dn [B, 1, ⌈H/2⌉, ⌈W/2⌉]` and `range` (`(dmin, R)`
/// per item, f32). Views may be channel ranges of larger buffers; `out` must not
/// share a buffer with the inputs.
pub fn record_mixture_forward(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    z: &Fmap,
    dn: &Fmap,
    range: &Arc<GpuBuffer>,
    out: &Fmap,
) {
    check_z_out("record_mixture_forward", z, out);
    let (dh, dw) = (z.h.div_ceil(2), z.w.div_ceil(2));
    assert!(
        dn.c == 1 && dn.b == z.b && (dn.h, dn.w) == (dh, dw),
        "record_mixture_forward: Dn must be [{}, 1, {dh}, {dw}], is [{}, {}, {}, {}]",
        z.b,
        dn.b,
        dn.c,
        dn.h,
        dn.w
    );
    check_range("record_mixture_forward", range, z.b);
    check_distinct("record_mixture_forward", out, &[&z.buf, &dn.buf, range]);
    let n = z.b * z.plane();
    let p = OutputTrainParams {
        n: word(n),
        h: word(z.h),
        w: word(z.w),
        dh: word(dh),
        dw: word(dw),
        z: ViewWords::of(z),
        dn: ViewWords::of(dn),
        out: ViewWords::of(out),
    };
    let bindings = vec![uniform(gpu, &p), z.binding(), dn.binding(), range.into(), out.binding()];
    list.push(label, KernelSpec::new(Shader::DdlOutputTrain), bindings, n, 0);
}

/// The backward of the output activations: `dz [B, 6, H, W]` from
/// `dout [B, 7, H, W]`, with the forward's `z`, `range` and `out` (its mode
/// channel says where the depth gradient goes). `dz` is overwritten, not
/// accumulated.
pub struct MixtureBackward<'a> {
    pub z: &'a Fmap,
    pub out: &'a Fmap,
    pub range: &'a Arc<GpuBuffer>,
    pub dout: &'a Fmap,
    pub dz: &'a Fmap,
}

/// Records [`MixtureBackward`].
pub fn record_mixture_backward_pass(gpu: &Gpu, list: &mut CommandList, label: &'static str, m: &MixtureBackward) {
    let MixtureBackward { z, out, range, dout, dz } = *m;
    check_z_out("record_mixture_backward", z, out);
    for (f, name, c) in [(dout, "dout", ch::GRAD), (dz, "dZ", ch::Z)] {
        assert!(
            f.c == c && (f.b, f.h, f.w) == (z.b, z.h, z.w),
            "record_mixture_backward: {name} must be [{}, {c}, {}, {}]",
            z.b,
            z.h,
            z.w
        );
    }
    check_range("record_mixture_backward", range, z.b);
    check_distinct("record_mixture_backward", dz, &[&z.buf, &out.buf, range, &dout.buf]);
    let n = z.b * z.plane();
    let p = OutputBwdParams {
        n: word(n),
        h: word(z.h),
        w: word(z.w),
        z: ViewWords::of(z),
        out: ViewWords::of(out),
        dout: ViewWords::of(dout),
        dz: ViewWords::of(dz),
    };
    let bindings = vec![
        uniform(gpu, &p),
        z.binding(),
        out.binding(),
        range.into(),
        dout.binding(),
        dz.binding(),
    ];
    list.push(label, KernelSpec::new(Shader::DdlOutputBwd), bindings, n, 0);
}

fn check_host(what: &str, z: usize, b: usize, h: usize, w: usize, range: usize) {
    assert_eq!(z, b * ch::Z * h * w, "{what}: Z must be [{b}, 6, {h}, {w}]");
    assert!(range >= 2 * b, "{what}: range needs (dmin, R) for each of the {b} items");
}

/// CPU twin of [`record_mixture_forward`], in f32.
pub fn mixture_forward_cpu(z: &[f32], dn: &[f32], range: &[f32], b: usize, h: usize, w: usize) -> Vec<f32> {
    mixture_forward_t(z, dn, range, b, h, w)
}

/// [`mixture_forward_cpu`] in any precision (f64 for finite differences).
pub fn mixture_forward_t<T: Real>(z: &[T], dn: &[T], range: &[T], b: usize, h: usize, w: usize) -> Vec<T> {
    check_host("mixture_forward_cpu", z.len(), b, h, w, range.len());
    let (dh, dw, n) = (h.div_ceil(2), w.div_ceil(2), h * w);
    assert_eq!(dn.len(), b * dh * dw, "mixture_forward_cpu: Dn must be [{b}, 1, {dh}, {dw}]");
    let mut out = vec![T::of(0.0); b * ch::OUT * n];
    for bi in 0..b {
        let (dmin, r) = (range[2 * bi], range[2 * bi + 1]);
        let zb = &z[bi * ch::Z * n..][..ch::Z * n];
        let ob = &mut out[bi * ch::OUT * n..][..ch::OUT * n];
        for i in 0..n {
            let up = dn[bi * dh * dw + (i / w / 2) * dw + (i % w) / 2];
            let mu0 = zb[i].tanh();
            let mu1 = zb[n + i].tanh();
            let s0 = sigma_unit(zb[2 * n + i]).0 * r;
            let s1 = sigma_unit(zb[3 * n + i]).0 * r;
            let pi0 = sigmoid(zb[4 * n + i]);
            let edge = sigmoid(zb[5 * n + i]);
            let m0 = pi0 / s0 > (T::of(1.0) - pi0) / s1;
            let c0 = (up + mu0) * r + dmin;
            let c1 = (up + mu1) * r + dmin;
            let mode = T::of(if m0 { 1.0 } else { 0.0 });
            for (k, v) in [if m0 { c0 } else { c1 }, c0, c1, s0, s1, pi0, edge, mode].into_iter().enumerate() {
                ob[k * n + i] = v;
            }
        }
    }
    out
}

/// CPU twin of [`record_mixture_backward_pass`], in f32: `dZ [B, 6, H, W]`.
pub fn mixture_backward_cpu(z: &[f32], out: &[f32], range: &[f32], dout: &[f32], b: usize, h: usize, w: usize) -> Vec<f32> {
    mixture_backward_t(z, out, range, dout, b, h, w)
}

/// [`mixture_backward_cpu`] in any precision.
pub fn mixture_backward_t<T: Real>(z: &[T], out: &[T], range: &[T], dout: &[T], b: usize, h: usize, w: usize) -> Vec<T> {
    check_host("mixture_backward_cpu", z.len(), b, h, w, range.len());
    let n = h * w;
    assert_eq!(out.len(), b * ch::OUT * n, "mixture_backward_cpu: out must be [{b}, 8, {h}, {w}]");
    assert_eq!(
        dout.len(),
        b * ch::GRAD * n,
        "mixture_backward_cpu: dout must be [{b}, 7, {h}, {w}]"
    );
    let one = T::of(1.0);
    let zero = T::of(0.0);
    let mut dz = vec![zero; b * ch::Z * n];
    for bi in 0..b {
        let r = range[2 * bi + 1];
        let zb = &z[bi * ch::Z * n..][..ch::Z * n];
        let gb = &dout[bi * ch::GRAD * n..][..ch::GRAD * n];
        let mode = &out[bi * ch::OUT * n + ch::MODE * n..][..n];
        let db = &mut dz[bi * ch::Z * n..][..ch::Z * n];
        for i in 0..n {
            let g = |c: usize| gb[c * n + i];
            let m0 = mode[i] > T::of(0.5);
            let gd = g(ch::DEPTH);
            let mu0 = zb[i].tanh();
            let mu1 = zb[n + i].tanh();
            let pi0 = sigmoid(zb[4 * n + i]);
            let edge = sigmoid(zb[5 * n + i]);
            let sigma = |zv: T, up: T| {
                let s = sigmoid(zv);
                if sigma_unit(zv).1 { up * r * (s * (one - s)) } else { zero }
            };
            db[i] = (g(ch::MU0) + if m0 { gd } else { zero }) * r * (one - mu0 * mu0);
            db[n + i] = (g(ch::MU1) + if m0 { zero } else { gd }) * r * (one - mu1 * mu1);
            db[2 * n + i] = sigma(zb[2 * n + i], g(ch::SIGMA0));
            db[3 * n + i] = sigma(zb[3 * n + i], g(ch::SIGMA1));
            db[4 * n + i] = g(ch::PI0) * (pi0 * (one - pi0));
            db[5 * n + i] = g(ch::EDGE) * (edge * (one - edge));
        }
    }
    dz
}
