//! The PatchMatch kernels (shaders/pm_*.wgsl) as recordable operations, each
//! with a plain CPU version that follows the same arithmetic (SPEC 3).

use std::sync::Arc;

use crate::gpu::buffer::Binding;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};
use crate::nn::Mlp;

// ---- sampling, mirrored from shaders/shared/common.wgsl ------------------------------

/// Four bilinear taps (flat indices y*w+x) and their weights; taps outside
/// the plane have weight 0 and a clamped index.
#[derive(Clone, Copy, Debug)]
pub struct Taps {
    pub idx: [usize; 4],
    pub wt: [f32; 4],
}

impl Taps {
    pub fn sample(&self, plane: &[f32]) -> f32 {
        (0..4).map(|q| self.wt[q] * plane[self.idx[q]]).sum()
    }
}

pub fn bilinear_taps(u: f32, v: f32, w: usize, h: usize) -> Taps {
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let ix = [x0 as i64, x0 as i64 + 1, x0 as i64, x0 as i64 + 1];
    let iy = [y0 as i64, y0 as i64, y0 as i64 + 1, y0 as i64 + 1];
    let base = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
    let mut t = Taps { idx: [0; 4], wt: [0.0; 4] };
    for q in 0..4 {
        let inside = ix[q] >= 0 && ix[q] < w as i64 && iy[q] >= 0 && iy[q] < h as i64;
        t.wt[q] = if inside { base[q] } else { 0.0 };
        let cx = ix[q].clamp(0, w as i64 - 1) as usize;
        let cy = iy[q].clamp(0, h as i64 - 1) as usize;
        t.idx[q] = cy * w + cx;
    }
    t
}

/// Variant A (warping): exact pixel position, zero padding.
pub fn taps_variant_a(px: f32, py: f32, w: usize, h: usize) -> Taps {
    let xn = px / ((w as f32 - 1.0) / 2.0) - 1.0;
    let yn = py / ((h as f32 - 1.0) / 2.0) - 1.0;
    bilinear_taps((xn + 1.0) * ((w as f32 - 1.0) / 2.0), (yn + 1.0) * ((h as f32 - 1.0) / 2.0), w, h)
}

/// Variant B (neighbour sampling): align_corners=False on a (W-1) normalisation, border clamp.
pub fn taps_variant_b(px: f32, py: f32, w: usize, h: usize) -> Taps {
    let xn = px / ((w as f32 - 1.0) / 2.0) - 1.0;
    let yn = py / ((h as f32 - 1.0) / 2.0) - 1.0;
    let u = ((xn + 1.0) * (w as f32 / 2.0) - 0.5).clamp(0.0, w as f32 - 1.0);
    let v = ((yn + 1.0) * (h as f32 / 2.0) - 0.5).clamp(0.0, h as f32 - 1.0);
    bilinear_taps(u, v, w, h)
}

/// 3x3 neighbourhood offset k as (row, column).
pub fn grid9(k: usize) -> (f32, f32) {
    ((k / 3) as f32 - 1.0, (k % 3) as f32 - 1.0)
}

/// The 8 propagation neighbours (3x3 without the centre), (row, column).
pub fn ring8(k: usize) -> (f32, f32) {
    grid9(if k >= 4 { k + 1 } else { k })
}

fn hash_u32(v: u32) -> u32 {
    let s = v.wrapping_mul(747796405).wrapping_add(2891336453);
    let w = ((s >> ((s >> 28) + 4)) ^ s).wrapping_mul(277803737);
    (w >> 22) ^ w
}

/// The seeded jitter of the stratified initialisation, as the shader draws it.
pub fn uniform01(seed: u32, pixel: u32, k: u32) -> f32 {
    let h = hash_u32(hash_u32(hash_u32(seed) ^ pixel) ^ k.wrapping_mul(0x9e3779b9));
    (h >> 8) as f32 / 16777216.0
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

// ---- parameters ---------------------------------------------------------------

/// `struct PmParams` of `shaders/shared/common.wgsl`, field for field (its size is checked
/// against naga's layout in `tests/shaders_validate.rs`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PmParamsBlock {
    /// (1/dmax, 1/dmin, dmin, dmax)
    pub depth: [f32; 4],
    /// (perturbation step in inverse depth, fixed jitter in [0, 1) or -1 for random, -, -)
    pub misc: [f32; 4],
    /// (random seed, window x, window y, whole view's width or 0), at the stage's scale
    pub seed: [u32; 4],
}

/// Host copy of the `PmParams` uniform.
#[derive(Clone, Copy, Debug)]
pub struct PmParams {
    pub inv_dmax: f32,
    pub inv_dmin: f32,
    pub depth_min: f32,
    pub depth_max: f32,
    /// Perturbation step in inverse depth.
    pub step: f32,
    /// Fixed jitter in [0, 1), or `None` for seeded draws.
    pub fixed_jitter: Option<f32>,
    pub seed: u32,
    /// For a window of a larger view: its corner `(x, y)` and the view's width, at this
    /// stage's scale; seeded draws are then keyed by the view's pixel. `None`: a whole view.
    pub window: Option<(u32, u32, u32)>,
}

impl PmParams {
    pub fn new(depth_min: f32, depth_max: f32, interval_scale: f32, fixed_jitter: Option<f32>, seed: u32) -> Self {
        let (inv_dmax, inv_dmin) = (1.0 / depth_max, 1.0 / depth_min);
        PmParams {
            inv_dmax,
            inv_dmin,
            depth_min,
            depth_max,
            step: (inv_dmin - inv_dmax) * interval_scale,
            fixed_jitter,
            seed,
            window: None,
        }
    }

    /// The same parameters for the window at `(x, y)` of a view `width` wide (stage scale).
    pub fn in_window(self, window: Option<(u32, u32, u32)>) -> Self {
        PmParams { window, ..self }
    }

    /// The pixel index seeded draws are keyed by: the whole view's, for a window.
    pub fn draw_index(&self, pixel: u32, w: u32) -> u32 {
        match self.window {
            Some((x, y, gw)) => (pixel / w + y) * gw + pixel % w + x,
            None => pixel,
        }
    }

    /// The uniform block, [`PmParamsBlock`].
    pub fn bytes(&self) -> Vec<u8> {
        let b = PmParamsBlock {
            depth: [self.inv_dmax, self.inv_dmin, self.depth_min, self.depth_max],
            misc: [self.step, self.fixed_jitter.unwrap_or(-1.0), 0.0, 0.0],
            seed: match self.window {
                Some((x, y, gw)) => [self.seed, x, y, gw],
                None => [self.seed, 0, 0, 0],
            },
        };
        bytemuck::bytes_of(&b).to_vec()
    }

    fn norm_inv(&self, d: f32) -> f32 {
        (1.0 / d - self.inv_dmax) / (self.inv_dmin - self.inv_dmax)
    }
}

/// A warp block, the `array<vec4<f32>, 4>` uniform of shaders/shared/warp_source.wgsl:
/// `[R | t]` rows, then (view index, first-view flag, -, -) as u32 bits.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WarpBlock {
    pub rows: [[f32; 4]; 3],
    pub view: u32,
    pub first: u32,
    pub unused: [u32; 2],
}

/// Bytes of a [`WarpBlock`].
pub fn warp_bytes(rows: &[[f32; 4]; 3], view: u32, first: bool) -> Vec<u8> {
    let b = WarpBlock {
        rows: *rows,
        view,
        first: first as u32,
        unused: [0; 2],
    };
    bytemuck::bytes_of(&b).to_vec()
}

/// The evaluation neighbourhood of a stage: per-pixel offsets `[18, H, W]`
/// of its 9 taps (a tensor on the device, a slice on the host) and their
/// base dilation.
#[derive(Clone, Copy)]
pub struct EvalOffsets<T> {
    pub offsets: T,
    pub dilation: usize,
}

/// What warping one source view reads: its warp block (a uniform buffer on
/// the device, the `[R | t]` rows on the host), the reference features
/// (`[H, W, C]`), the source features (`[SH, SW, C]`, a crop of its own size
/// when a view runs in tiles) and the hypotheses `[NH, H, W]`.
#[derive(Clone, Copy)]
pub struct WarpView<W, T> {
    pub warp: W,
    pub ref_feat: T,
    pub src_feat: T,
    pub hyp: T,
    /// `(SH, SW)`, the source features' height and width.
    pub src_size: (usize, usize),
}

/// A [`WarpView`] on the device.
pub type GpuWarpView<'a> = WarpView<&'a Arc<GpuBuffer>, &'a GpuTensor>;
impl GpuWarpView<'_> {
    /// The first four bindings of the warping kernels: warp block,
    /// reference features, source features, hypotheses.
    fn bindings(&self) -> Vec<Binding> {
        vec![
            self.warp.into(),
            (&self.ref_feat.buffer).into(),
            (&self.src_feat.buffer).into(),
            (&self.hyp.buffer).into(),
        ]
    }
}

/// A [`WarpView`] on the host.
pub type HostWarpView<'a> = WarpView<&'a [[f32; 4]; 3], &'a [f32]>;

/// What hypothesis generation reads: the `PmParams` uniform, the previous
/// depth (`None` for the stratified initialisation), the propagation
/// offsets, and the perturbation samples and propagation dilation.
pub struct HypothesisInputs<'a> {
    pub params: &'a Arc<GpuBuffer>,
    pub prev_depth: Option<&'a GpuTensor>,
    pub prop_offsets: Option<&'a GpuTensor>,
    pub samples: usize,
    pub prop_dilation: usize,
}

/// What the score kernel reads: hypotheses `[NH, H, W]`, their costs,
/// the feature weights `[9, H, W]` and the evaluation neighbourhood.
#[derive(Clone, Copy)]
pub struct ScoreInputs<T> {
    pub hyp: T,
    pub cost: T,
    pub fw: T,
    pub eval: EvalOffsets<T>,
}

/// How depth is regressed: the spatial aggregation's `sigma` and whether the
/// expectation runs over inverse depth (stage 1's last iteration).
#[derive(Clone, Copy, Debug)]
pub struct Regression {
    pub sigma: f32,
    pub inverse: bool,
}

/// Where the score kernel writes: `prob [NH, H, W]` and `depth [H, W]`.
pub struct ScoreOutputs<'a> {
    pub prob: &'a GpuTensor,
    pub depth: &'a GpuTensor,
}

/// Stage geometry shared by the kernels.
#[derive(Clone, Copy, Debug)]
pub struct PmShape {
    pub h: usize,
    pub w: usize,
    /// Feature channels and correlation groups.
    pub c: usize,
    pub g: usize,
}

impl PmShape {
    fn hw(&self) -> usize {
        self.h * self.w
    }
}

// ---- hypotheses -----------------------------------------------------------------

/// Hypothesis generation (shaders/infer/pm_hypotheses.wgsl) into `out [NS + P, H, W]`.
pub fn record_hypotheses(gpu: &Gpu, list: &mut CommandList, inp: &HypothesisInputs, out: &GpuTensor, s: PmShape) {
    let HypothesisInputs {
        params,
        prev_depth,
        prop_offsets,
        samples: ns,
        prop_dilation,
    } = *inp;
    let p = out.shape[0] - ns;
    let init = prev_depth.is_none();
    let dummy = &gpu.dummy_storage(); // bound where this instance reads nothing
    let spec = KernelSpec::new(Shader::PmHypotheses)
        .plane(s.h, s.w)
        .u("NS", ns)
        .b("INIT", init)
        .u("P", p)
        .u("PD", prop_dilation)
        .u("NH", ns + p);
    let prev = prev_depth.map(|t| &t.buffer).unwrap_or(dummy);
    let offs = prop_offsets.filter(|_| p > 0).map(|t| &t.buffer).unwrap_or(dummy);
    list.push_shaped(
        gpu,
        "hypotheses",
        spec,
        vec![params.into(), prev.into(), offs.into(), (&out.buffer).into()],
        s.hw(),
        0,
    );
}

pub fn hypotheses_cpu(
    prm: &PmParams,
    prev_depth: Option<&[f32]>,
    prop_offsets: &[f32],
    s: PmShape,
    ns: usize,
    p: usize,
    pd: usize,
) -> Vec<f32> {
    let hw = s.hw();
    let nh = ns + p;
    let stratum = |pixel: usize, k: usize| {
        let u = prm
            .fixed_jitter
            .unwrap_or_else(|| uniform01(prm.seed, prm.draw_index(pixel as u32, s.w as u32), k as u32));
        1.0 / (prm.inv_dmax + (k as f32 + u) / ns as f32 * (prm.inv_dmin - prm.inv_dmax))
    };
    let perturbed = |pixel: usize, i: usize| {
        let k = i as f32 - (ns / 2) as f32;
        1.0 / (1.0 / prev_depth.unwrap()[pixel] + k * prm.step).clamp(prm.inv_dmax, prm.inv_dmin)
    };
    let hyp = |pixel: usize, i: usize| {
        if prev_depth.is_none() {
            stratum(pixel, i)
        } else {
            perturbed(pixel, i)
        }
    };
    let mut out = vec![0f32; nh * hw];
    for px in 0..hw {
        let (x, y) = ((px % s.w) as f32, (px / s.w) as f32);
        let mut v: Vec<f32> = (0..ns).map(|i| hyp(px, i)).collect();
        if p > 0 {
            for j in 0..p {
                let scale = if j >= 8 { 2.0 } else { 1.0 } * pd as f32;
                let (dy, dx) = ring8(j % 8);
                let sx = x + (dx * scale + prop_offsets[2 * j * hw + px]);
                let sy = y + (dy * scale + prop_offsets[(2 * j + 1) * hw + px]);
                let t = taps_variant_b(sx, sy, s.w, s.h);
                v.push((0..4).filter(|&q| t.wt[q] != 0.0).map(|q| t.wt[q] * hyp(t.idx[q], ns / 2)).sum());
            }
            v.sort_by(f32::total_cmp);
        }
        for (i, d) in v.iter().enumerate() {
            out[i * hw + px] = *d;
        }
    }
    out
}

// ---- feature weights ----------------------------------------------------------------

fn correlate(a: &[f32], b: &[f32], g: usize) -> Vec<f32> {
    let cg = a.len() / g;
    (0..g)
        .map(|gi| (0..cg).map(|j| a[gi * cg + j] * b[gi * cg + j]).sum::<f32>() / cg as f32)
        .collect()
}

fn sample_hwc(feat: &[f32], c: usize, t: &Taps) -> Vec<f32> {
    (0..c).map(|ch| (0..4).map(|q| t.wt[q] * feat[t.idx[q] * c + ch]).sum()).collect()
}

/// Evaluation position of neighbour k at pixel px (variant B taps).
fn eval_taps(offsets: &[f32], s: PmShape, ed: usize, px: usize, k: usize) -> Taps {
    let hw = s.hw();
    let (dy, dx) = grid9(k);
    let x = (px % s.w) as f32 + (dx * ed as f32 + offsets[2 * k * hw + px]);
    let y = (px / s.w) as f32 + (dy * ed as f32 + offsets[(2 * k + 1) * hw + px]);
    taps_variant_b(x, y, s.w, s.h)
}

pub fn record_feature_weights(
    gpu: &Gpu,
    list: &mut CommandList,
    feat: &GpuTensor,
    eval: EvalOffsets<&GpuTensor>,
    mlp: &Arc<GpuBuffer>,
    out: &GpuTensor,
    s: PmShape,
) {
    let (eval_offsets, ed) = (eval.offsets, eval.dilation);
    let spec = KernelSpec::new(Shader::PmFeatureWeights)
        .plane(s.h, s.w)
        .u("C", s.c)
        .u("G", s.g)
        .u("ED", ed);
    let macs = (s.hw() * 9 * (5 * s.c + 16 * s.g + 136)) as u64;
    list.push_shaped(
        gpu,
        "feature_weights",
        spec,
        vec![
            (&feat.buffer).into(),
            (&eval_offsets.buffer).into(),
            mlp.into(),
            (&out.buffer).into(),
        ],
        s.hw(),
        macs,
    );
}

pub fn feature_weights_cpu(feat: &[f32], offsets: &[f32], mlp: &Mlp, s: PmShape, ed: usize) -> Vec<f32> {
    let hw = s.hw();
    let mut out = vec![0f32; 9 * hw];
    for px in 0..hw {
        let centre = &feat[px * s.c..(px + 1) * s.c];
        for k in 0..9 {
            let sampled = sample_hwc(feat, s.c, &eval_taps(offsets, s, ed, px, k));
            out[k * hw + px] = sigmoid(mlp.cpu(&correlate(&sampled, centre, s.g)));
        }
    }
    out
}

// ---- warping ----------------------------------------------------------------------------

/// Group correlation of the reference feature with the source warped to depth `d`.
fn warped_correlation(rows: &[[f32; 4]; 3], ref_feat: &[f32], src: (&[f32], (usize, usize)), s: PmShape, px: usize, d: f32) -> Vec<f32> {
    let (src_feat, (sh, sw)) = src;
    let (x, y) = ((px % s.w) as f32, (px / s.w) as f32);
    let r = |i: usize| rows[i][0] * x + rows[i][1] * y + rows[i][2];
    let q = [0, 1, 2].map(|i| r(i) * d + rows[i][3]);
    if q[2] <= 1e-3 {
        return vec![0.0; s.g];
    }
    let t = taps_variant_a(q[0] / q[2], q[1] / q[2], sw, sh);
    correlate(&sample_hwc(src_feat, s.c, &t), &ref_feat[px * s.c..(px + 1) * s.c], s.g)
}

/// View weights of one view into `out [V, H, W]` (plane from the warp block),
/// keeping its correlations in `sim [G, NH, H, W]`. Two kernels: partial
/// maxima over groups of hypotheses, then their max.
pub fn record_view_weight(
    gpu: &Gpu,
    list: &mut CommandList,
    view: &GpuWarpView,
    mlp: &Arc<GpuBuffer>,
    out: &GpuTensor,
    sim: &GpuTensor,
    s: PmShape,
) {
    let nh = view.hyp.shape[0];
    let dpi = WARP_HYPOTHESES_PER_INVOCATION;
    let ndg = nh.div_ceil(dpi);
    let part = gpu.tensor(&[ndg, s.h, s.w]);
    let spec = warp_spec(Shader::PmViewWeight, s, view, nh);
    let macs = (s.hw() * nh * (5 * s.c + 16 * s.g + 136)) as u64;
    let mut b = view.bindings();
    b.extend([mlp.into(), (&part.buffer).into(), (&sim.buffer).into()]);
    list.push_shaped(gpu, "view_weights", spec, b, s.hw() * ndg, macs);
    let spec = KernelSpec::new(Shader::PmViewWeightMax).plane(s.h, s.w).u("NDG", ndg);
    list.push_shaped(
        gpu,
        "view_weights",
        spec,
        vec![view.warp.into(), (&part.buffer).into(), (&out.buffer).into()],
        s.hw(),
        0,
    );
}

/// `agg (+)= VW_v * sim_v` from correlations stored by `record_view_weight`.
pub fn record_accumulate(
    gpu: &Gpu,
    list: &mut CommandList,
    warp: &Arc<GpuBuffer>,
    sim: &GpuTensor,
    view_weights: &GpuTensor,
    agg: &GpuTensor,
    s: PmShape,
) {
    let n = sim.len();
    let nh = sim.shape[1];
    let spec = KernelSpec::new(Shader::PmAccumulate).plane(s.h, s.w).u("G", s.g).u("NH", nh);
    list.push_shaped(
        gpu,
        "accumulate",
        spec,
        vec![
            warp.into(),
            (&sim.buffer).into(),
            (&view_weights.buffer).into(),
            (&agg.buffer).into(),
        ],
        n,
        n as u64,
    );
}

/// CPU twin of `record_view_weight`'s correlation output for one view.
pub fn correlations_cpu(rows: &[[f32; 4]; 3], ref_feat: &[f32], src_feat: &[f32], hyp: &[f32], s: PmShape) -> Vec<f32> {
    let hw = s.hw();
    let nh = hyp.len() / hw;
    let mut out = vec![0f32; s.g * nh * hw];
    for d in 0..nh {
        for px in 0..hw {
            for (g, c) in warped_correlation(rows, ref_feat, (src_feat, (s.h, s.w)), s, px, hyp[d * hw + px])
                .into_iter()
                .enumerate()
            {
                out[(g * nh + d) * hw + px] = c;
            }
        }
    }
    out
}

/// One view's weight plane `[H, W]`.
pub fn view_weight_cpu(rows: &[[f32; 4]; 3], ref_feat: &[f32], src_feat: &[f32], hyp: &[f32], mlp: &Mlp, s: PmShape) -> Vec<f32> {
    let hw = s.hw();
    let nh = hyp.len() / hw;
    (0..hw)
        .map(|px| {
            (0..nh)
                .map(|d| sigmoid(mlp.cpu(&warped_correlation(rows, ref_feat, (src_feat, (s.h, s.w)), s, px, hyp[d * hw + px]))))
                .fold(0f32, f32::max)
        })
        .collect()
}

/// Hypotheses one warping invocation handles: they share one load of the
/// reference feature. On lavapipe 8 ran 1.1x (64 channels) to 2x (32) faster than 1.
pub const WARP_HYPOTHESES_PER_INVOCATION: usize = 8;
// pm_view_weight unrolls the MLPs of at most 8 hypotheses per invocation
const _: () = assert!(WARP_HYPOTHESES_PER_INVOCATION >= 1 && WARP_HYPOTHESES_PER_INVOCATION <= 8);

/// The constants of the two kernels that warp a source view
/// (shaders/shared/warp_source.wgsl): map size, source size, channels, groups, hypotheses.
fn warp_spec(shader: Shader, s: PmShape, view: &GpuWarpView, nh: usize) -> KernelSpec {
    let (sh, sw) = view.src_size;
    let spec = KernelSpec::new(shader)
        .plane(s.h, s.w)
        .u("SH", sh)
        .u("SW", sw)
        .u("C", s.c)
        .u("G", s.g);
    spec.u("NH", nh).u("DPI", WARP_HYPOTHESES_PER_INVOCATION)
}

pub fn record_warp_accumulate(
    gpu: &Gpu,
    list: &mut CommandList,
    view: &GpuWarpView,
    view_weights: &GpuTensor,
    agg: &GpuTensor,
    s: PmShape,
) {
    let nh = view.hyp.shape[0];
    let spec = warp_spec(Shader::PmWarpAccumulate, s, view, nh);
    let mut b = view.bindings();
    b.extend([(&view_weights.buffer).into(), (&agg.buffer).into()]);
    list.push_shaped(
        gpu,
        "warp_accumulate",
        spec,
        b,
        s.hw() * nh.div_ceil(WARP_HYPOTHESES_PER_INVOCATION),
        (s.hw() * nh * 5 * s.c) as u64,
    );
}

/// `agg [G, NH, H, W]` (+)= VW_v * Sim_v for view `view` (overwrites when `first`).
pub fn warp_accumulate_cpu(src: &HostWarpView, view_weights: &[f32], view: usize, first: bool, agg: &mut [f32], s: PmShape) {
    let WarpView {
        warp: rows,
        ref_feat,
        src_feat,
        hyp,
        src_size,
    } = *src;
    let hw = s.hw();
    let nh = hyp.len() / hw;
    for d in 0..nh {
        for px in 0..hw {
            let corr = warped_correlation(rows, ref_feat, (src_feat, src_size), s, px, hyp[d * hw + px]);
            let vw = view_weights[view * hw + px];
            for (g, c) in corr.iter().enumerate().take(s.g) {
                let o = (g * nh + d) * hw + px;
                agg[o] = if first { vw * c } else { agg[o] + vw * c };
            }
        }
    }
}

// ---- similarity, score, confidence ----------------------------------------------------

pub fn record_similarity(
    gpu: &Gpu,
    list: &mut CommandList,
    agg: &GpuTensor,
    view_weights: &GpuTensor,
    mlp: &Arc<GpuBuffer>,
    cost: &GpuTensor,
    s: PmShape,
) {
    let (nh, nv) = (cost.shape[0], view_weights.shape[0]);
    let spec = KernelSpec::new(Shader::PmSimilarity)
        .plane(s.h, s.w)
        .u("G", s.g)
        .u("NH", nh)
        .u("V", nv);
    let b = vec![
        (&agg.buffer).into(),
        (&view_weights.buffer).into(),
        mlp.into(),
        (&cost.buffer).into(),
    ];
    list.push_shaped(gpu, "similarity", spec, b, s.hw() * nh, (s.hw() * nh * (16 * s.g + 136)) as u64);
}

pub fn similarity_cpu(agg: &[f32], view_weights: &[f32], mlp: &Mlp, s: PmShape, nh: usize) -> Vec<f32> {
    let hw = s.hw();
    let nv = view_weights.len() / hw;
    let mut cost = vec![0f32; nh * hw];
    for d in 0..nh {
        for px in 0..hw {
            let wsum = 1e-5 + (0..nv).map(|v| view_weights[v * hw + px]).sum::<f32>();
            let x: Vec<f32> = (0..s.g).map(|g| agg[(g * nh + d) * hw + px] / wsum).collect();
            cost[d * hw + px] = mlp.cpu(&x);
        }
    }
    cost
}

/// Spatial aggregation, softmax and regression into `prob [NH, H, W]` and `depth [H, W]`.
pub fn record_score(
    gpu: &Gpu,
    list: &mut CommandList,
    params: &Arc<GpuBuffer>,
    inp: &ScoreInputs<&GpuTensor>,
    reg: Regression,
    out: &ScoreOutputs,
    s: PmShape,
) {
    let ScoreInputs { hyp, cost, fw, eval } = *inp;
    let (eval_offsets, ed) = (eval.offsets, eval.dilation);
    let (prob, depth) = (out.prob, out.depth);
    let Regression {
        sigma: interval_scale,
        inverse,
    } = reg;
    let nh = hyp.shape[0];
    let spec = KernelSpec::new(Shader::PmScore)
        .plane(s.h, s.w)
        .u("NH", nh)
        .u("ED", ed)
        .f("SIGMA", interval_scale)
        .b("INVERSE", inverse);
    let b = vec![
        params.into(),
        (&hyp.buffer).into(),
        (&cost.buffer).into(),
        (&fw.buffer).into(),
        (&eval_offsets.buffer).into(),
        (&prob.buffer).into(),
        (&depth.buffer).into(),
    ];
    list.push_shaped(gpu, "score", spec, b, s.hw(), (s.hw() * nh * 9 * 10) as u64);
}

/// CPU twin of [`record_score`]: (prob, depth).
pub fn score_cpu(prm: &PmParams, inp: &ScoreInputs<&[f32]>, s: PmShape, reg: Regression) -> (Vec<f32>, Vec<f32>) {
    let ScoreInputs { hyp, cost, fw, eval } = *inp;
    let (offsets, ed) = (eval.offsets, eval.dilation);
    let Regression { sigma, inverse } = reg;
    let hw = s.hw();
    let nh = hyp.len() / hw;
    let mut prob = vec![0f32; nh * hw];
    let mut depth = vec![0f32; hw];
    for px in 0..hw {
        let taps: Vec<Taps> = (0..9).map(|k| eval_taps(offsets, s, ed, px, k)).collect();
        let score: Vec<f32> = (0..nh)
            .map(|d| {
                let plane = &hyp[d * hw..(d + 1) * hw];
                let xd = prm.norm_inv(plane[px]);
                let (mut wsum, mut ssum) = (0f32, 0f32);
                for (k, t) in taps.iter().enumerate() {
                    let xn: f32 = (0..4).map(|q| t.wt[q] * prm.norm_inv(plane[t.idx[q]])).sum();
                    let sn = t.sample(&cost[d * hw..(d + 1) * hw]);
                    let r = ((xn - xd).abs() / sigma).clamp(0.0, 4.0);
                    let w = sigmoid(4.0 - 2.0 * r) * fw[k * hw + px];
                    wsum += w;
                    ssum += w * sn;
                }
                ssum / wsum
            })
            .collect();
        let m = score.iter().cloned().fold(f32::MIN, f32::max);
        let e: Vec<f32> = score.iter().map(|v| (v - m).exp()).collect();
        let es: f32 = e.iter().sum();
        let mut expect = 0f32;
        for d in 0..nh {
            let pr = e[d] / es;
            prob[d * hw + px] = pr;
            expect += if inverse { d as f32 * pr } else { pr * hyp[d * hw + px] };
        }
        depth[px] = if inverse {
            let (a, b) = (1.0 / hyp[px], 1.0 / hyp[(nh - 1) * hw + px]);
            1.0 / (a + expect / (nh - 1) as f32 * (b - a))
        } else {
            expect
        };
    }
    (prob, depth)
}

pub fn record_confidence(gpu: &Gpu, list: &mut CommandList, prob: &GpuTensor, conf: &GpuTensor) {
    let (nh, h, w) = (prob.shape[0], prob.shape[1], prob.shape[2]);
    let spec = KernelSpec::new(Shader::PmConfidence).plane(h, w).u("NH", nh);
    list.push_shaped(
        gpu,
        "confidence",
        spec,
        vec![(&prob.buffer).into(), (&conf.buffer).into()],
        h * w,
        0,
    );
}

pub fn confidence_cpu(prob: &[f32], nh: usize) -> Vec<f32> {
    let hw = prob.len() / nh;
    (0..hw)
        .map(|px| {
            let e: f32 = (0..nh).map(|d| d as f32 * prob[d * hw + px]).sum();
            let idx = e.trunc().clamp(0.0, (nh - 1) as f32) as i64;
            (idx - 1..=idx + 2)
                .filter(|&d| d >= 0 && d < nh as i64)
                .map(|d| prob[d as usize * hw + px])
                .sum()
        })
        .collect()
}
