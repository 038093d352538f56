//! The DDL-MVS training loss of the refinement head (SPEC 7, items 2-6) on the
//! GPU, forward and gradient, with its CPU twin.
//!
//! Inputs: the mixture output `out [B, 8, H, W]` of
//! [`crate::nn::mixture::record_mixture_forward`] (channels 0..6 are read: D0,
//! Mu0, Mu1, sigma0, sigma1, pi0, edge), ground truth `gt [B, 1, H, W]` and
//! `mask [B, 1, H, W]` (valid where mask > 0.5); `N` = valid pixels of the
//! whole batch. With SL1 = PyTorch's smooth-L1 (threshold `huber_beta`):
//!
//! * `L_d = Σ_valid SL1(D0 - GT) / N` (the PatchMatch-stage terms are not part
//!   of head training);
//! * `E_gt = 1` where `|2 g(y,x) - g(y,x-1) - g(y,x+1)| > tau` or the same along
//!   y (first/last column, row: that direction never), over all pixels, mask ignored;
//!   `L_e = w_edge · Σ_all SL1(edge - E_gt) / (B H W)`;
//! * `T = Σ_valid (|2D0(y,x) - D0(y,x-1) - D0(y,x+1)| + |2D0(y,x) - D0(y-1,x) - D0(y+1,x)|) · exp(smooth_beta · edge(y,x))`,
//!   each difference only where its centre is an interior column / row, mask
//!   and edge taken at the centre pixel (its neighbours may be invalid and
//!   still get a gradient); `L_s = w_smooth · T / N`;
//! * `p = pi0 e^{-|Mu0-g|/sigma0} / (2 sigma0) + (1-pi0) e^{-|Mu1-g|/sigma1} / (2 sigma1)`,
//!   `L_b = w_bimodal · Σ_valid -ln(p + 1e-5) / N`;
//! * two terms beyond SPEC 7, off by default (issue 18: the head's two modes
//!   collapsed into one and its edge map barely told depth edges from texture):
//!   `edge_pos` multiplies the edge term where `E_gt = 1` (about 7 % of the
//!   pixels), and `L_surf = w_surfaces · Σ_valid,step -ln(p(g_alt) + 1e-5) / N`
//!   asks the mixture to give density also to the *other* surface at a depth
//!   step: over the valid pixels of the `(2 radius + 1)²` window, `lo` / `hi` are
//!   the least / greatest GT, and where `hi - lo > tau`, `g_alt` is the one of
//!   them farther from the pixel's own GT (`hi` on a tie);
//! * `total = w_depth · L_d + L_s + L_e + L_b + L_surf`. As the reference prints them,
//!   `L_d` is unweighted (it enters the total twice), the other three include
//!   their weights.
//!
//! These readings were settled against the reference training step
//! (`reference/ddl/ddl_head_seed23.temple_view00.safetensors`): every term to
//! 6 digits and every channel of `train.grad_output.*` (tests/train_loss.rs).
//! Where N = 0 the masked terms and their gradients are 0 (PyTorch would give NaN).
//!
//! GPU: `ddl_loss_partials` (fixed chunks of [`LOSS_CHUNK`] pixels, in order),
//! `reduce_rows`, `ddl_loss_finalize` (the terms buffer), `ddl_loss_grad` (reads
//! N from the terms buffer, nothing from the host, so a recorded list can be
//! replayed every step). Deterministic: no atomics, fixed summation order.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::{Fmap, uniform, word};
use crate::nn::mixture::{Real, ch};
use crate::nn::reduce::ReduceRows;

/// Pixels per partial sum of the forward reduction (GPU and CPU twin alike).
pub const LOSS_CHUNK: usize = 256;

/// Rows of the partial-sum matrix: count, depth, smoothness, edge, bimodal, surfaces.
const ROWS: usize = 6;

/// Elements of the terms buffer: `[total, L_d, L_s, L_e, L_b, N, L_surf, 0]`.
pub const TERMS_LEN: usize = 8;

/// Constants of the loss; `Default` is SPEC 7 (DTU-like millimetre depths).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossConfig {
    /// Edge threshold on GT's second differences (depth units; 5 mm on DTU).
    pub tau: f32,
    /// Smooth-L1 threshold of the depth and edge terms (PyTorch's beta, 1).
    pub huber_beta: f32,
    /// Weight of L_d in the total (2).
    pub w_depth: f32,
    /// Weight of the smoothness sum (2.5).
    pub w_smooth: f32,
    /// Weight of the edge term (8).
    pub w_edge: f32,
    /// Exponent factor of the edge-aware weight exp(smooth_beta · edge) (-20).
    pub smooth_beta: f32,
    /// Weight of the bimodal NLL (1).
    pub w_bimodal: f32,
    /// Factor of the edge term on ground-truth edge pixels (1: SPEC 7).
    pub edge_pos: f32,
    /// Weight of the other-surface NLL (0: SPEC 7, the term is off).
    pub w_surfaces: f32,
    /// Half-size of the other-surface window in pixels (2: a 5×5 window).
    pub surface_radius: u32,
}

impl LossConfig {
    /// The other-surface window's half-size the kernels use: 0 (the centre
    /// alone, no step ever) where the term is off.
    pub fn radius(&self) -> u32 {
        if self.w_surfaces == 0.0 { 0 } else { self.surface_radius }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            tau: 5.0,
            huber_beta: 1.0,
            w_depth: 2.0,
            w_smooth: 2.5,
            w_edge: 8.0,
            smooth_beta: -20.0,
            w_bimodal: 1.0,
            edge_pos: 1.0,
            w_surfaces: 0.0,
            surface_radius: 2,
        }
    }
}

/// The loss and its terms (weighted as in the total, except `depth`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms {
    /// `w_depth · depth + smooth + edge + bimodal`.
    pub total: f32,
    /// L_d, unweighted (the total holds `w_depth · depth`).
    pub depth: f32,
    /// L_s = w_smooth · T / N.
    pub smooth: f32,
    /// L_e = w_edge · mean SL1(E_gt, edge).
    pub edge: f32,
    /// L_b = w_bimodal · mean NLL.
    pub bimodal: f32,
    /// N, valid pixels of the batch.
    pub count: f32,
    /// L_surf = w_surfaces · mean other-surface NLL (0 where the term is off).
    pub surfaces: f32,
}

impl LossTerms {
    fn from_slice(v: &[f32]) -> LossTerms {
        LossTerms {
            total: v[0],
            depth: v[1],
            smooth: v[2],
            edge: v[3],
            bimodal: v[4],
            count: v[5],
            surfaces: v[6],
        }
    }
}

fn check_maps(out: &Fmap, gt: &Fmap, mask: &Fmap, dout: &Fmap) {
    let (b, h, w) = (out.b, out.h, out.w);
    assert!(b * h * w > 0, "record_loss: empty maps");
    assert!(
        out.c >= ch::GRAD,
        "record_loss: the mixture output needs channels 0..7 (D0 .. edge), has {}",
        out.c
    );
    for (name, m, c) in [("gt", gt, 1), ("mask", mask, 1), ("dout", dout, ch::GRAD)] {
        m.expect_shape(&format!("record_loss: {name}"), (b, c, h, w));
    }
    for m in [out, gt, mask] {
        assert!(
            !Arc::ptr_eq(&dout.buf, &m.buf),
            "record_loss: dout must not share a buffer with the inputs"
        );
    }
}

/// The loss kernels' one parameter block (`struct P` of
/// shaders/shared/ddl_loss_params.wgsl), shared by all three.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LossBlock {
    pub n: u32,
    pub h: u32,
    pub w: u32,
    pub out_off: u32,
    pub out_bs: u32,
    pub gt_off: u32,
    pub gt_bs: u32,
    pub mask_off: u32,
    pub mask_bs: u32,
    pub dout_off: u32,
    pub dout_bs: u32,
    pub chunk: u32,
    pub nchunks: u32,
    pub radius: u32,
    pub npx: f32,
    pub tau: f32,
    pub beta: f32,
    pub smooth_beta: f32,
    pub w_depth: f32,
    pub w_smooth: f32,
    pub w_edge: f32,
    pub w_bimodal: f32,
    pub edge_pos: f32,
    pub w_surfaces: f32,
}

/// The maps the loss reads and writes.
pub struct LossMaps<'a> {
    /// The mixture output `[B, >= 7, H, W]`.
    pub out: &'a Fmap,
    pub gt: &'a Fmap,
    pub mask: &'a Fmap,
    /// `[total, L_d, L_s, L_e, L_b, N, L_surf, 0]` (at least 8 floats).
    pub terms: &'a Arc<GpuBuffer>,
    /// d total / d out channels 0..6, `[B, 7, H, W]`, a buffer of its own.
    pub dout: &'a Fmap,
}

impl LossBlock {
    fn of(cfg: &LossConfig, m: &LossMaps, nchunks: usize) -> LossBlock {
        let u = word;
        let out = m.out;
        LossBlock {
            n: u(out.b * out.plane()),
            h: u(out.h),
            w: u(out.w),
            out_off: u(out.offset),
            out_bs: u(out.bstride),
            gt_off: u(m.gt.offset),
            gt_bs: u(m.gt.bstride),
            mask_off: u(m.mask.offset),
            mask_bs: u(m.mask.bstride),
            dout_off: u(m.dout.offset),
            dout_bs: u(m.dout.bstride),
            chunk: u(LOSS_CHUNK),
            nchunks: u(nchunks),
            radius: cfg.radius(),
            npx: (out.b * out.plane()) as f32,
            tau: cfg.tau,
            beta: cfg.huber_beta,
            smooth_beta: cfg.smooth_beta,
            w_depth: cfg.w_depth,
            w_smooth: cfg.w_smooth,
            w_edge: cfg.w_edge,
            w_bimodal: cfg.w_bimodal,
            edge_pos: cfg.edge_pos,
            w_surfaces: cfg.w_surfaces,
        }
    }
}

/// Records the loss: `m.terms` receives `[total, L_d, L_s, L_e, L_b, N, L_surf, 0]`
/// and `m.dout` d total / d out channels 0..6 (overwritten). Scratch buffers
/// live as long as the list.
pub fn record_loss(gpu: &Gpu, list: &mut CommandList, label: &'static str, cfg: &LossConfig, m: &LossMaps) {
    check_maps(m.out, m.gt, m.mask, m.dout);
    assert!(
        m.terms.size >= (4 * TERMS_LEN) as u64,
        "record_loss: the terms buffer needs {TERMS_LEN} floats"
    );
    let n = m.out.b * m.out.plane();
    let nchunks = n.div_ceil(LOSS_CHUNK);
    let part = gpu.buffer((ROWS * nchunks * 4) as u64);
    let sums = gpu.buffer((ROWS * 4) as u64);
    let p = uniform(gpu, &LossBlock::of(cfg, m, nchunks));
    let (out, gt, mask) = (m.out.binding(), m.gt.binding(), m.mask.binding());
    let b = vec![p.clone(), out.clone(), gt.clone(), mask.clone(), (&part).into()];
    list.push(label, KernelSpec::new(Shader::DdlLossPartials), b, nchunks, 0);
    ReduceRows::sums(&part, ROWS, nchunks, &sums, 0).record(gpu, list, label);
    let b = vec![p.clone(), (&sums).into(), m.terms.into()];
    list.push(label, KernelSpec::new(Shader::DdlLossFinalize), b, 1, 0);
    let b = vec![p, out, gt, mask, m.terms.into(), m.dout.binding()];
    list.push(label, KernelSpec::new(Shader::DdlLossGrad), b, n, 0);
}

/// Reads the terms buffer written by [`record_loss`] (waits for the device).
pub fn read_terms(gpu: &Gpu, terms: &Arc<GpuBuffer>) -> Result<LossTerms> {
    if terms.size < (4 * TERMS_LEN) as u64 {
        return Err(Error::Invalid(format!(
            "read_terms: the terms buffer holds {} bytes, needs {}",
            terms.size,
            4 * TERMS_LEN
        )));
    }
    Ok(LossTerms::from_slice(&gpu.read_range(terms, 0, TERMS_LEN)?))
}

/// CPU twin of [`record_loss`] in f32: the terms and `dout [B, 7, H, W]`.
/// `out` is `[B, 8, H, W]` (the mode channel is not read), `gt`, `mask` `[B, 1, H, W]`.
pub fn loss_cpu(cfg: &LossConfig, out: &[f32], gt: &[f32], mask: &[f32], b: usize, h: usize, w: usize) -> (LossTerms, Vec<f32>) {
    let (t, d) = loss_cpu_t(cfg, out, gt, mask, b, h, w);
    (LossTerms::from_slice(&t), d)
}

/// [`loss_cpu`] in any precision (f64 for finite differences): the terms as
/// `[total, L_d, L_s, L_e, L_b, N, L_surf]` and `dout`.
pub fn loss_cpu_t<T: Real>(cfg: &LossConfig, out: &[T], gt: &[T], mask: &[T], b: usize, h: usize, w: usize) -> ([T; 7], Vec<T>) {
    let n = b * h * w;
    assert_eq!(out.len(), b * ch::OUT * h * w, "loss_cpu: out must be [{b}, 8, {h}, {w}]");
    assert!(gt.len() == n && mask.len() == n, "loss_cpu: gt and mask must be [{b}, 1, {h}, {w}]");
    let m = Maps {
        out,
        gt,
        mask,
        h,
        w,
        c: Consts::of(cfg),
    };
    // forward: per-chunk sums in pixel order, then the chunks in order (as the GPU)
    let mut sums = [T::of(0.0); ROWS];
    for c0 in (0..n).step_by(LOSS_CHUNK) {
        let mut acc = [T::of(0.0); ROWS];
        for q in c0..(c0 + LOSS_CHUNK).min(n) {
            for (a, v) in acc.iter_mut().zip(m.pixel_terms(q)) {
                *a += v;
            }
        }
        for (s, a) in sums.iter_mut().zip(acc) {
            *s += a;
        }
    }
    let terms = m.c.finalize(sums, n);
    let inv_n = m.c.inv(terms[5]);
    let mut dout = vec![T::of(0.0); b * ch::GRAD * h * w];
    for q in 0..n {
        let g = m.pixel_grad(q, inv_n, n);
        let (bi, yx) = (q / (h * w), q % (h * w));
        for (k, v) in g.into_iter().enumerate() {
            dout[(bi * ch::GRAD + k) * h * w + yx] = v;
        }
    }
    (terms, dout)
}

/// The loss constants in the twin's precision.
struct Consts<T> {
    tau: T,
    beta: T,
    sbeta: T,
    w_depth: T,
    w_smooth: T,
    w_edge: T,
    w_bimodal: T,
    edge_pos: T,
    w_surfaces: T,
    radius: usize,
}

impl<T: Real> Consts<T> {
    fn of(c: &LossConfig) -> Self {
        let f = T::of;
        Consts {
            tau: f(c.tau),
            beta: f(c.huber_beta),
            sbeta: f(c.smooth_beta),
            w_depth: f(c.w_depth),
            w_smooth: f(c.w_smooth),
            w_edge: f(c.w_edge),
            w_bimodal: f(c.w_bimodal),
            edge_pos: f(c.edge_pos),
            w_surfaces: f(c.w_surfaces),
            radius: c.radius() as usize,
        }
    }

    /// 1 / N, or 0 where N = 0.
    fn inv(&self, count: T) -> T {
        if count > T::of(0.0) { T::of(1.0) / count } else { T::of(0.0) }
    }

    /// `ddl_loss_finalize`: the six sums to `[total, L_d, L_s, L_e, L_b, N, L_surf]`.
    fn finalize(&self, s: [T; ROWS], npx: usize) -> [T; 7] {
        let inv = self.inv(s[0]);
        let depth = s[1] * inv;
        let smooth = self.w_smooth * s[2] * inv;
        let edge = self.w_edge * (s[3] / T::of(npx as f32));
        let bimodal = self.w_bimodal * s[4] * inv;
        let surfaces = self.w_surfaces * s[5] * inv;
        let total = self.w_depth * depth + smooth + edge + bimodal + surfaces;
        [total, depth, smooth, edge, bimodal, s[0], surfaces]
    }

    /// The edge term's factor at a pixel whose edge ground truth is `egt`.
    fn edge_factor(&self, egt: T) -> T {
        T::of(1.0) + (self.edge_pos - T::of(1.0)) * egt
    }

    fn sl1(&self, e: T) -> T {
        smooth_l1(e, self.beta)
    }

    fn dsl1(&self, e: T) -> T {
        smooth_l1_grad(e, self.beta)
    }
}

/// PyTorch's smooth-L1 with threshold `beta` (shaders/shared/smooth_l1.wgsl).
pub fn smooth_l1<T: Real>(e: T, beta: T) -> T {
    let a = e.abs();
    if a < beta {
        T::of(0.5) * a * a / beta
    } else {
        a - T::of(0.5) * beta
    }
}

/// Its derivative (sign(0) = 0).
pub fn smooth_l1_grad<T: Real>(e: T, beta: T) -> T {
    if e.abs() < beta { e / beta } else { e.sign() }
}

/// d [-ln(p + 1e-5)] / d (Mu0, Mu1, sigma0, sigma1, pi0) times `scale` at the
/// target depth `t` (as `nll_grad` in ddl_loss_grad.wgsl).
fn nll_grad<T: Real>(mu: [T; 2], s: [T; 2], pi0: T, t: T, scale: T) -> [T; 5] {
    let one = T::of(1.0);
    let (e0, e1) = (mu[0] - t, mu[1] - t);
    let a0 = laplace(one, e0, s[0]);
    let a1 = laplace(one, e1, s[1]);
    let k = -scale / (pi0 * a0 + (one - pi0) * a1 + T::of(1e-5));
    let k0 = k * pi0 * a0;
    let k1 = k * (one - pi0) * a1;
    [
        -k0 * e0.sign() / s[0],
        -k1 * e1.sign() / s[1],
        k0 * (e0.abs() / s[0] - one) / s[0],
        k1 * (e1.abs() / s[1] - one) / s[1],
        k * (a0 - a1),
    ]
}

/// Laplacian density `pi exp(-|e| / s) / (2 s)`.
fn laplace<T: Real>(pi: T, e: T, s: T) -> T {
    pi * (-(e.abs()) / s).exp() / (T::of(2.0) * s)
}

/// The loss inputs of one batch, indexed by flat pixel `q = (b * H + y) * W + x`.
struct Maps<'a, T> {
    out: &'a [T],
    gt: &'a [T],
    mask: &'a [T],
    h: usize,
    w: usize,
    c: Consts<T>,
}

impl<T: Real> Maps<'_, T> {
    /// Channel `c` of the output at pixel `q`.
    fn o(&self, c: usize, q: usize) -> T {
        let plane = self.h * self.w;
        self.out[(q / plane * ch::OUT + c) * plane + q % plane]
    }
    fn valid(&self, q: usize) -> bool {
        self.mask[q] > T::of(0.5)
    }
    fn xy(&self, q: usize) -> (usize, usize) {
        (q % self.w, q / self.w % self.h)
    }
    /// Whether the x and y stencils centred at `q` exist (interior column, row).
    fn interior(&self, q: usize) -> (bool, bool) {
        let (x, y) = self.xy(q);
        (x >= 1 && x + 1 < self.w, y >= 1 && y + 1 < self.h)
    }
    /// Second difference of `v` centred at `q` with neighbours `q ∓ step`.
    fn second(&self, v: impl Fn(usize) -> T, q: usize, step: usize) -> T {
        T::of(2.0) * v(q) - v(q - step) - v(q + step)
    }
    fn edge_gt(&self, q: usize) -> T {
        let (in_x, in_y) = self.interior(q);
        let g = |i: usize| self.gt[i];
        let e = (in_x && self.second(g, q, 1).abs() > self.c.tau) || (in_y && self.second(g, q, self.w).abs() > self.c.tau);
        T::of(if e { 1.0 } else { 0.0 })
    }
    /// `(|d2x|, |d2y|)` of D0 at `q` (0 where a stencil does not exist).
    fn smooth_abs(&self, q: usize) -> (T, T) {
        let (in_x, in_y) = self.interior(q);
        let d = |i: usize| self.o(ch::DEPTH, i);
        let zero = T::of(0.0);
        let ax = if in_x { self.second(d, q, 1).abs() } else { zero };
        let ay = if in_y { self.second(d, q, self.w).abs() } else { zero };
        (ax, ay)
    }
    /// `other_surface` of ddl_loss_partials.wgsl: the other surface's depth at a
    /// valid pixel whose window holds a depth step, or `None`.
    fn other_surface(&self, q: usize) -> Option<T> {
        let (r, plane) = (self.c.radius, self.h * self.w);
        let (x, y) = self.xy(q);
        let base = q - q % plane;
        let gv = self.gt[q];
        let (mut lo, mut hi) = (gv, gv);
        for yy in y.saturating_sub(r)..=(y + r).min(self.h - 1) {
            for xx in x.saturating_sub(r)..=(x + r).min(self.w - 1) {
                let i = base + yy * self.w + xx;
                if self.valid(i) {
                    lo = if self.gt[i] < lo { self.gt[i] } else { lo };
                    hi = if self.gt[i] > hi { self.gt[i] } else { hi };
                }
            }
        }
        (hi - lo > self.c.tau).then_some(if hi - gv >= gv - lo { hi } else { lo })
    }
    /// The mixture density at depth `t` at pixel `q`.
    fn density(&self, q: usize, t: T) -> T {
        let pi0 = self.o(ch::PI0, q);
        laplace(pi0, self.o(ch::MU0, q) - t, self.o(ch::SIGMA0, q))
            + laplace(T::of(1.0) - pi0, self.o(ch::MU1, q) - t, self.o(ch::SIGMA1, q))
    }
    fn edge_weight(&self, q: usize) -> T {
        (self.c.sbeta * self.o(ch::EDGE, q)).exp()
    }

    /// `ddl_loss_partials` for one pixel: count, SL1 depth, smoothness, SL1 edge, NLL,
    /// other-surface NLL.
    fn pixel_terms(&self, q: usize) -> [T; ROWS] {
        let zero = T::of(0.0);
        let gv = self.gt[q];
        let egt = self.edge_gt(q);
        let edge = self.c.sl1(self.o(ch::EDGE, q) - egt) * self.c.edge_factor(egt);
        if !self.valid(q) {
            return [zero, zero, zero, edge, zero, zero];
        }
        let (ax, ay) = self.smooth_abs(q);
        let smooth = (ay + ax) * self.edge_weight(q);
        let nll = -(self.density(q, gv) + T::of(1e-5)).ln();
        let surfaces = self.other_surface(q).map_or(zero, |t| -(self.density(q, t) + T::of(1e-5)).ln());
        [T::of(1.0), self.c.sl1(self.o(ch::DEPTH, q) - gv), smooth, edge, nll, surfaces]
    }

    /// d|second difference of D0 at centre c along `step`| / dD0(c) times the
    /// edge weight, where that stencil counts (valid centre with the stencil inside).
    fn arm(&self, c: usize, step: usize, counts: bool) -> T {
        if !counts || !self.valid(c) {
            return T::of(0.0);
        }
        self.second(|i| self.o(ch::DEPTH, i), c, step).sign() * self.edge_weight(c)
    }

    /// d T / d D0(q): its own two stencils (weight 2) and the four whose centre
    /// is a neighbour (weight -1), gathered as `ddl_loss_grad` does.
    fn smooth_grad(&self, q: usize) -> T {
        let (x, y) = self.xy(q);
        let (in_x, in_y) = self.interior(q);
        let (w, h) = (self.w, self.h);
        let centre = self.arm(q, 1, in_x) + self.arm(q, w, in_y);
        let side = |ok: bool, c: usize, step: usize| if ok { self.arm(c, step, true) } else { T::of(0.0) };
        let around =
            side(x >= 2, q.wrapping_sub(1), 1) + side(x + 2 < w, q + 1, 1) + side(y >= 2, q.wrapping_sub(w), w) + side(y + 2 < h, q + w, w);
        T::of(2.0) * centre - around
    }

    /// `ddl_loss_grad` for one pixel: d total / d (D0, Mu0, Mu1, sigma0, sigma1, pi0, edge).
    fn pixel_grad(&self, q: usize, inv_n: T, npx: usize) -> [T; ch::GRAD] {
        let c = &self.c;
        let zero = T::of(0.0);
        let cs = c.w_smooth * inv_n;
        let gv = self.gt[q];
        let g_smooth = cs * self.smooth_grad(q);
        let egt = self.edge_gt(q);
        let g_edge = c.w_edge * c.dsl1(self.o(ch::EDGE, q) - egt) * c.edge_factor(egt) / T::of(npx as f32);
        if !self.valid(q) {
            return [g_smooth, zero, zero, zero, zero, zero, g_edge];
        }
        let (ax, ay) = self.smooth_abs(q);
        let g_edge = g_edge + cs * c.sbeta * self.edge_weight(q) * (ay + ax);
        let g_depth = c.w_depth * inv_n * c.dsl1(self.o(ch::DEPTH, q) - gv) + g_smooth;
        let mu = [self.o(ch::MU0, q), self.o(ch::MU1, q)];
        let sg = [self.o(ch::SIGMA0, q), self.o(ch::SIGMA1, q)];
        let pi0 = self.o(ch::PI0, q);
        let mut g = nll_grad(mu, sg, pi0, gv, c.w_bimodal * inv_n);
        if let Some(t) = self.other_surface(q) {
            let a = nll_grad(mu, sg, pi0, t, c.w_surfaces * inv_n);
            g.iter_mut().zip(a).for_each(|(g, a)| *g += a);
        }
        [g_depth, g[0], g[1], g[2], g[3], g[4], g_edge]
    }
}
