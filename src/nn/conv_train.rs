//! Convolution kernels for training (SPEC 4, 4.2): the forward pass with the
//! weights in a storage buffer (the optimizer writes them), the gradient with
//! respect to the input (backward data) and with respect to the weights and
//! bias (backward weight), for `Conv2d` and `ConvTranspose2d(k3, s2, p1, op1)`.
//! Weights stay in PyTorch's layouts: `[cout, cin, k, k]` for a convolution,
//! `[cin, cout, 3, 3]` for the transposed one.
//!
//! Four WGSL kernels do the work, every shape a run-time parameter; kernel
//! size, stride, padding and whether rows are 4-aligned (then rows are loaded
//! and stored as vec4s) select one of a few compiled variants:
//! * `conv2d_pack`: copies the weight into the layout the next kernel reads
//!   (8 output channels side by side per tap), flipped and transposed for the
//!   backward data of a stride-1 convolution. It is recorded before every use,
//!   so a replayed command list follows the optimizer's updates.
//! * `conv2d_train`: a direct or a transposed convolution of a packed weight.
//!   The backward data of each layer is one of these: a stride-1 convolution's
//!   is the direct form with flipped weights, a stride-2 convolution's the
//!   transposed form, and `ConvTranspose2d`'s the direct form with stride 2.
//! * `conv2d_bwd_weight` / `conv2d_bwd_bias`: partial sums over fixed chunks
//!   of rows, then `reduce_rows` adds the chunks in order: deterministic.
//!
//! Each public recording function has a CPU twin on dense `[B, C, H, W]`
//! slices (`*_cpu`, f32 in and out, summed in f64; `*_f64` for gradient checks).

use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::conv::{ConvKind, ConvShape, Shaped};
use crate::nn::fmap::{Fmap, ParamSlice, ViewWords, uniform, word};
use crate::nn::mixture::Real;
use crate::nn::reduce::ReduceRows;

/// The geometry of one convolution layer as trained: channels, kind and
/// whether it has a bias. `ConvKind::Transposed` is PyTorch's
/// `ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    pub cin: usize,
    pub cout: usize,
    pub kind: ConvKind,
    pub bias: bool,
}

/// Invocations a weight-gradient pass aims for: enough workgroups for every
/// core even for the smallest layers, few enough partial sums to add.
const BWD_WEIGHT_INVOCATIONS: usize = 2048;
/// The same for the bias gradient (one channel per invocation and chunk).
const BWD_BIAS_INVOCATIONS: usize = 256;

impl Shaped for ConvGeom {
    fn shape(&self) -> ConvShape {
        ConvShape::new(self.cin, self.cout, self.kind)
    }
}

impl ConvGeom {
    /// A `Conv2d(cin, cout, k, stride, pad)` (dilation 1).
    pub fn conv(cin: usize, cout: usize, k: usize, stride: usize, pad: usize, bias: bool) -> Self {
        ConvGeom {
            cin,
            cout,
            kind: ConvKind::Conv { k, stride, pad, dil: 1 },
            bias,
        }
    }

    /// A `ConvTranspose2d(cin, cout, 3, stride 2, padding 1, output_padding 1)` without bias.
    pub fn transposed(cin: usize, cout: usize) -> Self {
        ConvGeom {
            cin,
            cout,
            kind: ConvKind::Transposed,
            bias: false,
        }
    }

    /// The weight's PyTorch shape: `[cout, cin, k, k]`, or `[cin, cout, 3, 3]` when transposed.
    pub fn weight_shape(&self) -> [usize; 4] {
        let k = self.ksize();
        match self.kind {
            ConvKind::Conv { .. } => [self.cout, self.cin, k, k],
            ConvKind::Transposed => [self.cin, self.cout, k, k],
        }
    }

    /// Multiply-accumulates of one pass (see [`ConvShape::macs`]).
    pub fn macs(&self, batch: usize, h: usize, w: usize) -> u64 {
        self.shape().macs(batch, h, w)
    }

    /// Whether the GPU kernels handle this geometry: dilation 1 and
    /// k1/k3/k5 at stride 1 (padding below k), or k3 p1 / k5 p2 at stride 2,
    /// or the transposed convolution. The CPU twins take any geometry.
    pub fn gpu_supported(&self) -> bool {
        match self.kind {
            ConvKind::Conv { k, stride, pad, dil } => {
                dil == 1 && matches!(k, 1 | 3 | 5) && ((stride == 1 && pad < k) || (stride == 2 && k > 1 && pad == (k - 1) / 2))
            }
            ConvKind::Transposed => true,
        }
    }

    fn assert_gpu_supported(&self) {
        assert!(
            self.gpu_supported(),
            "convolution training kernels: unsupported geometry {:?} (need dilation 1, k1/k3/k5 at stride 1 with padding < k, or k3 p1 / k5 p2 at stride 2)",
            self.kind
        );
        assert!(
            !(self.bias && self.kind == ConvKind::Transposed),
            "convolution training kernels: a transposed convolution has no bias here"
        );
    }
}

// ---- recording ---------------------------------------------------------

/// Panics unless `f` is a `[b, c, h, w]` view that lies inside its buffer.
fn check_map(what: &str, f: &Fmap, (b, c, h, w): (usize, usize, usize, usize)) {
    f.expect_shape(what, (b, c, h, w));
    let item = c * h * w;
    assert!(
        b <= 1 || f.bstride >= item,
        "{what}: batch stride {} is smaller than one item ({item})",
        f.bstride
    );
    let end = f.offset + b.saturating_sub(1) * f.bstride + item;
    assert!(
        end as u64 * 4 <= f.buf.size,
        "{what}: the view ends at element {end}, past its buffer ({} elements)",
        f.buf.size / 4
    );
}

/// Panics unless `s` holds at least `need` elements inside its buffer.
fn check_param(what: &str, s: &ParamSlice, need: usize) {
    assert!(
        s.len >= need,
        "{what}: parameter slice of {} elements, the layer needs {need}",
        s.len
    );
    assert!(
        (s.offset + need) as u64 * 4 <= s.buf.size,
        "{what}: parameter slice ends past its buffer"
    );
}

fn check_distinct(what: &str, read: &Fmap, written: &Fmap) {
    assert!(
        read.buf.id != written.buf.id,
        "{what}: input and output views share a buffer (wgpu cannot bind one buffer for reading and writing)"
    );
}

/// The batch size shared by two maps.
fn same_batch(what: &str, a: &Fmap, b: &Fmap) -> usize {
    assert_eq!(a.b, b.b, "{what}: batch sizes differ ({} and {})", a.b, b.b);
    a.b
}

/// How `conv2d_pack` lays out a weight `[first][second][kk]` for one
/// `conv2d_train` dispatch: blocks of 8 channels over the second index when
/// `over_second`, else over the first; taps reversed when `flip`.
#[derive(Clone, Copy)]
struct Packing {
    first: usize,
    second: usize,
    kk: usize,
    over_second: bool,
    flip: bool,
}

/// `struct P` of conv2d_pack.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PackParams {
    pub first: u32,
    pub second: u32,
    pub kk: u32,
    pub w_off: u32,
    pub flags: u32,
}

/// `struct P` of conv2d_train.wgsl: the input and output maps, the bias offset and flags.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ConvTrainParams {
    pub batch: u32,
    pub cin: u32,
    pub h: u32,
    pub w: u32,
    pub input: ViewWords,
    pub cout: u32,
    pub oh: u32,
    pub ow: u32,
    pub output: ViewWords,
    pub bias_off: u32,
    pub flags: u32,
}

/// `struct P` of conv2d_bwd_weight.wgsl: the grid map (b, c, h, w, view),
/// the window map (c, h, w, view) and the chunking.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BwdWeightParams {
    pub batch: u32,
    pub ng: u32,
    pub gh: u32,
    pub gw: u32,
    pub grid: ViewWords,
    pub nwc: u32,
    pub wh: u32,
    pub ww: u32,
    pub window: ViewWords,
    pub chunk_rows: u32,
    pub nchunks: u32,
}

/// `struct P` of conv2d_bwd_bias.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BwdBiasParams {
    pub batch: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub dy: ViewWords,
    pub chunk_rows: u32,
    pub nchunks: u32,
}

/// Records the packing of weight `w` into a fresh buffer.
fn record_pack(gpu: &Gpu, list: &mut CommandList, label: &'static str, w: &ParamSlice, pk: Packing) -> Arc<GpuBuffer> {
    let Packing {
        first,
        second,
        kk,
        over_second,
        flip,
    } = pk;
    let (blocked, other) = if over_second { (second, first) } else { (first, second) };
    let n = blocked.div_ceil(8) * 8 * other * kk;
    let packed = gpu.buffer(n as u64 * 4);
    let p = PackParams {
        first: word(first),
        second: word(second),
        kk: word(kk),
        w_off: word(w.offset),
        flags: over_second as u32 | (flip as u32) << 1,
    };
    list.push(
        label,
        KernelSpec::new(Shader::Conv2dPack),
        vec![uniform(gpu, &p), w.binding(), (&packed).into()],
        n,
        0,
    );
    packed
}

/// One dispatch of `conv2d_train`: its form and geometry (the transposed form
/// always has stride 2 and padding (k - 1) / 2).
#[derive(Clone, Copy)]
struct Form {
    transposed: bool,
    k: usize,
    stride: usize,
    pad: usize,
}

/// Whether the rows of `f` start at multiples of 4 elements (then kernels
/// read them as aligned vec4s).
fn rows_aligned(f: &Fmap) -> bool {
    f.offset.is_multiple_of(4) && (f.b <= 1 || f.bstride.is_multiple_of(4)) && f.w.is_multiple_of(4)
}

/// For a kernel that reads windows of `win` input columns from column
/// `block start * stride - pad`: (OFF, NV), the shift of the window in its
/// aligned vec4s and their count (OFF = 0 when not aligned).
fn window_consts(pad: usize, win: usize, aligned: bool) -> (usize, usize) {
    let off = if aligned { (4 - pad % 4) % 4 } else { 0 };
    (off, (win + off).div_ceil(4))
}

impl Form {
    fn spec(&self, aligned: bool, sg: bool) -> KernelSpec {
        // stride, padding, and the columns and rows of input one block reads
        let (s, pad, win, rows) = if self.transposed {
            (1, 1, 10, if self.k == 5 { 4 } else { 3 })
        } else {
            (self.stride, self.pad, 7 * self.stride + self.k, 3 * self.stride + self.k)
        };
        let (off, nv) = window_consts(pad, win, aligned);
        KernelSpec::new(Shader::Conv2dTrain)
            .u("K", self.k)
            .u("S", s)
            .u("PAD", pad)
            .u("WIN", win)
            .u("OFF", off)
            .u("NV", nv)
            .u("NR", rows)
            .b("V4", aligned)
            .b("TRANSPOSED", self.transposed)
            .b("SG", sg)
    }

    /// Invocations covering an output of `oh` x `ow` with `cout` channels.
    /// With `sg` each channel block's invocations are padded to a multiple of
    /// 64, so that no subgroup spans two blocks.
    fn invocations(&self, batch: usize, cout: usize, oh: usize, ow: usize, sg: bool) -> usize {
        let cols = if self.transposed {
            ow.div_ceil(2).div_ceil(8)
        } else {
            ow.div_ceil(8)
        };
        let per = batch * oh.div_ceil(4) * cols;
        cout.div_ceil(8) * if sg { per.div_ceil(64) * 64 } else { per }
    }
}

/// One `conv2d_train` pass: `y (+)= form(x; packed w) (+ bias)`.
struct FormPass<'a> {
    form: Form,
    packing: Packing,
    x: &'a Fmap,
    w: &'a ParamSlice,
    bias: Option<&'a ParamSlice>,
    y: &'a Fmap,
    accumulate: bool,
    macs: u64,
}

/// Records the packing of `w` and the pass.
fn record_form(gpu: &Gpu, list: &mut CommandList, label: &'static str, f: &FormPass) {
    let FormPass { x, y, bias, .. } = *f;
    let packed = record_pack(gpu, list, label, f.w, f.packing);
    let p = ConvTrainParams {
        batch: word(x.b),
        cin: word(x.c),
        h: word(x.h),
        w: word(x.w),
        input: ViewWords::of(x),
        cout: word(y.c),
        oh: word(y.h),
        ow: word(y.w),
        output: ViewWords::of(y),
        bias_off: word(bias.map_or(0, |b| b.offset)),
        flags: bias.is_some() as u32 | (f.accumulate as u32) << 1,
    };
    let bias_binding = match bias {
        Some(b) => b.binding(),
        None => (&gpu.dummy_storage()).into(),
    };
    let bindings = vec![
        uniform(gpu, &p),
        x.binding(),
        (&packed).into(),
        bias_binding,
        y.binding(),
        x.binding(),
        y.binding(),
    ];
    list.push(
        label,
        f.form.spec(rows_aligned(x) && rows_aligned(y), gpu.subgroups()),
        bindings,
        f.form.invocations(x.b, y.c, y.h, y.w, gpu.subgroups()),
        f.macs,
    );
}

/// The operands of a training forward `y = conv(x; weight) (+ bias)`: `x`
/// `[B, cin, H, W]`, `y` `[B, cout, OH, OW]` (`out_size(H, W)`), the weight
/// in PyTorch's layout ([`ConvGeom::weight_shape`]), the bias exactly when
/// the layer has one.
pub struct ConvForward<'a> {
    pub x: &'a Fmap,
    pub weight: &'a ParamSlice,
    pub bias: Option<&'a ParamSlice>,
    pub y: &'a Fmap,
}

/// The operands of a backward data pass: `dx = dL/dx` (or `dx += dL/dx`
/// when `accumulate`, e.g. for a tensor that feeds two layers) from
/// `dy = dL/dy`. `dx` is `[B, cin, H, W]` (the input's size), `dy`
/// `[B, cout, OH, OW]`.
pub struct ConvBackwardData<'a> {
    pub dy: &'a Fmap,
    pub weight: &'a ParamSlice,
    pub dx: &'a Fmap,
    pub accumulate: bool,
}

/// The operands of a backward weight pass: `dw = dL/dw` from the forward's
/// input `x` and `dy` (PyTorch's layout, overwritten), and `db = Σ dy` per
/// output channel when `db` is given (the layer must have a bias then).
pub struct ConvBackwardWeight<'a> {
    pub x: &'a Fmap,
    pub dy: &'a Fmap,
    pub dw: &'a ParamSlice,
    pub db: Option<&'a ParamSlice>,
}

impl ConvGeom {
    /// Records the forward: no BatchNorm, no activation (separate kernels).
    /// Panics on mismatched shapes or a short slice (programming errors).
    pub fn record_forward(&self, gpu: &Gpu, list: &mut CommandList, label: &'static str, op: &ConvForward) {
        let ConvForward { x, weight, bias, y } = *op;
        self.assert_gpu_supported();
        let batch = same_batch("conv forward", x, y);
        check_map("conv forward: x", x, (batch, self.cin, x.h, x.w));
        let (oh, ow) = self.out_size(x.h, x.w);
        check_map("conv forward: y", y, (batch, self.cout, oh, ow));
        check_distinct("conv forward", x, y);
        check_param("conv forward: weight", weight, self.weight_len());
        assert_eq!(
            bias.is_some(),
            self.bias,
            "conv forward: a bias must be given exactly when the layer has one"
        );
        if let Some(b) = bias {
            check_param("conv forward: bias", b, self.cout);
        }
        let k = self.ksize();
        let (form, packing) = match self.kind {
            ConvKind::Conv { stride, pad, .. } => (Form::direct(k, stride, pad), Packing::conv_weight(self, false, false)),
            ConvKind::Transposed => (Form::transposed(3), Packing::transposed_weight(self, true)),
        };
        let pass = FormPass {
            form,
            packing,
            x,
            w: weight,
            bias,
            y,
            accumulate: false,
            macs: self.macs(batch, x.h, x.w),
        };
        record_form(gpu, list, label, &pass);
    }

    /// Records the backward data pass.
    pub fn record_backward_data(&self, gpu: &Gpu, list: &mut CommandList, label: &'static str, op: &ConvBackwardData) {
        let ConvBackwardData {
            dy,
            weight,
            dx,
            accumulate,
        } = *op;
        self.assert_gpu_supported();
        let batch = same_batch("conv backward data", dy, dx);
        check_map("conv backward data: dx", dx, (batch, self.cin, dx.h, dx.w));
        let (oh, ow) = self.out_size(dx.h, dx.w);
        check_map("conv backward data: dy", dy, (batch, self.cout, oh, ow));
        check_distinct("conv backward data", dy, dx);
        check_param("conv backward data: weight", weight, self.weight_len());
        let k = self.ksize();
        // a stride-1 conv's: the direct form with flipped, transposed weights; a
        // stride-2 conv's: the transposed form; ConvTranspose2d's: a stride-2 conv
        let (form, packing) = match self.kind {
            ConvKind::Conv { stride: 1, pad, .. } => (Form::direct(k, 1, k - 1 - pad), Packing::conv_weight(self, true, true)),
            ConvKind::Conv { .. } => (Form::transposed(k), Packing::conv_weight(self, true, false)),
            ConvKind::Transposed => (Form::direct(3, 2, 1), Packing::transposed_weight(self, false)),
        };
        let pass = FormPass {
            form,
            packing,
            x: dy,
            w: weight,
            bias: None,
            y: dx,
            accumulate,
            macs: self.macs(batch, dx.h, dx.w),
        };
        record_form(gpu, list, label, &pass);
    }

    /// Records the backward weight pass. Deterministic: fixed chunks of
    /// partial sums, added in chunk order by `reduce_rows`.
    pub fn record_backward_weight(&self, gpu: &Gpu, list: &mut CommandList, label: &'static str, op: &ConvBackwardWeight) {
        let ConvBackwardWeight { x, dy, dw, db } = *op;
        self.assert_gpu_supported();
        let batch = same_batch("conv backward weight", x, dy);
        check_map("conv backward weight: x", x, (batch, self.cin, x.h, x.w));
        let (oh, ow) = self.out_size(x.h, x.w);
        check_map("conv backward weight: dy", dy, (batch, self.cout, oh, ow));
        check_param("conv backward weight: dw", dw, self.weight_len());
        let (grid, window, stride, pad) = match self.kind {
            ConvKind::Conv { stride, pad, .. } => (dy, x, stride, pad),
            ConvKind::Transposed => (x, dy, 2, 1),
        };
        let partials = WeightPartials {
            k: self.ksize(),
            stride,
            pad,
            grid,
            window,
            macs: self.macs(batch, x.h, x.w),
        };
        let (part, nchunks) = record_weight_partials(gpu, list, label, &partials);
        ReduceRows::sums(&part, self.weight_len(), nchunks, &dw.buf, dw.offset).record(gpu, list, label);
        if let Some(db) = db {
            assert!(self.bias, "conv backward weight: a bias gradient asked of a layer without bias");
            check_param("conv backward weight: db", db, self.cout);
            record_bias_grad(gpu, list, label, dy, db);
        }
    }
}

impl Form {
    /// The direct form at `stride` and `pad`.
    fn direct(k: usize, stride: usize, pad: usize) -> Form {
        Form {
            transposed: false,
            k,
            stride,
            pad,
        }
    }

    /// The transposed form (stride 2, padding (k - 1) / 2).
    fn transposed(k: usize) -> Form {
        Form {
            transposed: true,
            k,
            stride: 2,
            pad: (k - 1) / 2,
        }
    }
}

impl Packing {
    /// A convolution's weight `[cout][cin][k k]`, blocked over cin when `over_cin`.
    fn conv_weight(g: &ConvGeom, over_cin: bool, flip: bool) -> Packing {
        Packing {
            first: g.cout,
            second: g.cin,
            kk: g.ksize() * g.ksize(),
            over_second: over_cin,
            flip,
        }
    }

    /// A transposed convolution's weight `[cin][cout][3 3]`, blocked over cout when `over_cout`.
    fn transposed_weight(g: &ConvGeom, over_cout: bool) -> Packing {
        Packing {
            first: g.cin,
            second: g.cout,
            kk: 9,
            over_second: over_cout,
            flip: false,
        }
    }
}

/// Rows per chunk and chunk count for `rows` rows when each chunk spreads
/// over `per_chunk` invocations and the pass aims at `target` invocations.
fn chunk_plan(rows: usize, per_chunk: usize, target: usize) -> (usize, usize) {
    let want = target.div_ceil(per_chunk.max(1)).clamp(1, rows.max(1));
    let chunk_rows = rows.max(1).div_ceil(want);
    (chunk_rows, rows.max(1).div_ceil(chunk_rows))
}

/// The partial sums `part[row * nchunks + chunk]` of
/// `dw[i][c][ky][kx] = Σ grid[b, i, gy, gx] · window[b, c, gy·stride - pad + ky, gx·stride - pad + kx]`
/// (see conv2d_bwd_weight.wgsl).
struct WeightPartials<'a> {
    k: usize,
    stride: usize,
    pad: usize,
    grid: &'a Fmap,
    window: &'a Fmap,
    macs: u64,
}

/// Records the partial sums and returns (part, nchunks).
fn record_weight_partials(gpu: &Gpu, list: &mut CommandList, label: &'static str, wp: &WeightPartials) -> (Arc<GpuBuffer>, usize) {
    let WeightPartials {
        k,
        stride,
        pad,
        grid,
        window,
        macs,
    } = *wp;
    let groups_per_invocation = match k {
        1 => 16,
        3 => 8,
        _ => 4,
    };
    let grid_channels = if grid.c > 8 { 16 } else { 8 };
    let per_chunk = grid.c.div_ceil(grid_channels) * (window.c * k).div_ceil(groups_per_invocation);
    let (chunk_rows, nchunks) = chunk_plan(grid.b * grid.h, per_chunk, BWD_WEIGHT_INVOCATIONS);
    let part = gpu.buffer((grid.c * window.c * k * k * nchunks) as u64 * 4);
    let p = BwdWeightParams {
        batch: word(grid.b),
        ng: word(grid.c),
        gh: word(grid.h),
        gw: word(grid.w),
        grid: ViewWords::of(grid),
        nwc: word(window.c),
        wh: word(window.h),
        ww: word(window.w),
        window: ViewWords::of(window),
        chunk_rows: word(chunk_rows),
        nchunks: word(nchunks),
    };
    let aligned = rows_aligned(grid) && rows_aligned(window);
    let win = 7 * stride + k;
    let (off, nv) = window_consts(pad, win, aligned);
    let spec = KernelSpec::new(Shader::Conv2dBwdWeight)
        .u("K", k)
        .u("S", stride)
        .u("PAD", pad)
        .u("WIN", win)
        .u("OFF", off)
        .u("NV", nv)
        .u("R", groups_per_invocation)
        .u("GB", grid_channels)
        .b("V4", aligned);
    let bindings = vec![
        uniform(gpu, &p),
        grid.binding(),
        window.binding(),
        (&part).into(),
        grid.binding(),
        window.binding(),
    ];
    list.push(label, spec, bindings, nchunks * per_chunk, macs);
    (part, nchunks)
}

/// Records `db[o] = Σ_{b, y, x} dy[b, o, y, x]` (deterministic, like the weights).
fn record_bias_grad(gpu: &Gpu, list: &mut CommandList, label: &'static str, dy: &Fmap, db: &ParamSlice) {
    let (chunk_rows, nchunks) = chunk_plan(dy.b * dy.h, dy.c, BWD_BIAS_INVOCATIONS);
    let part = gpu.buffer((dy.c * nchunks) as u64 * 4);
    let p = BwdBiasParams {
        batch: word(dy.b),
        c: word(dy.c),
        h: word(dy.h),
        w: word(dy.w),
        dy: ViewWords::of(dy),
        chunk_rows: word(chunk_rows),
        nchunks: word(nchunks),
    };
    list.push(
        label,
        KernelSpec::new(Shader::Conv2dBwdBias),
        vec![uniform(gpu, &p), dy.binding(), (&part).into()],
        dy.c * nchunks,
        0,
    );
    ReduceRows::sums(&part, dy.c, nchunks, &db.buf, db.offset).record(gpu, list, label);
}

// ---- CPU twins -----------------------------------------------------------

/// Calls `f(x_index, y_index, w_index)` for every multiply-add of the layer
/// on dense `[B, C, H, W]` maps (x: the input, `h` x `w`; y: the output;
/// w: the weight in PyTorch's layout). Every twin below is built on it.
fn for_each_mac(g: &ConvGeom, b: usize, h: usize, w: usize, mut f: impl FnMut(usize, usize, usize)) {
    let (oh, ow) = g.out_size(h, w);
    let k = g.ksize();
    for bi in 0..b {
        let xb = bi * g.cin * h * w;
        let yb = bi * g.cout * oh * ow;
        match g.kind {
            ConvKind::Conv { stride, pad, dil, .. } => {
                let src = |o: usize, t: usize, n: usize| (o * stride + t * dil).checked_sub(pad).filter(|&v| v < n);
                for o in 0..g.cout {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            let yi = yb + (o * oh + oy) * ow + ox;
                            for i in 0..g.cin {
                                for ky in 0..k {
                                    let Some(iy) = src(oy, ky, h) else { continue };
                                    for kx in 0..k {
                                        let Some(ix) = src(ox, kx, w) else { continue };
                                        f(xb + (i * h + iy) * w + ix, yi, ((o * g.cin + i) * k + ky) * k + kx);
                                    }
                                }
                            }
                        }
                    }
                }
            }
            ConvKind::Transposed => {
                // out[o, Y, X] += in[i, yi, xi] * w[i, o, ky, kx], Y = 2 yi - 1 + ky, X = 2 xi - 1 + kx
                let dst = |i: usize, t: usize, n: usize| (2 * i + t).checked_sub(1).filter(|&v| v < n);
                for i in 0..g.cin {
                    for yi in 0..h {
                        for xi in 0..w {
                            let xidx = xb + (i * h + yi) * w + xi;
                            for o in 0..g.cout {
                                for ky in 0..3 {
                                    let Some(y) = dst(yi, ky, oh) else { continue };
                                    for kx in 0..3 {
                                        let Some(x) = dst(xi, kx, ow) else { continue };
                                        f(xidx, yb + (o * oh + y) * ow + x, ((i * g.cout + o) * 3 + ky) * 3 + kx);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

fn assert_len(what: &str, got: usize, want: usize) {
    assert_eq!(got, want, "{what}: {got} elements, expected {want}");
}

/// [`conv_forward_cpu`] in f64.
pub fn conv_forward_f64(g: &ConvGeom, x: &[f64], b: usize, h: usize, w: usize, weight: &[f64], bias: Option<&[f64]>) -> Vec<f64> {
    let (oh, ow) = g.out_size(h, w);
    assert_len("conv_forward_cpu: x", x.len(), b * g.cin * h * w);
    assert_len("conv_forward_cpu: weight", weight.len(), g.weight_len());
    let mut y = vec![0f64; b * g.cout * oh * ow];
    for_each_mac(g, b, h, w, |xi, yi, wi| y[yi] += x[xi] * weight[wi]);
    if let Some(bias) = bias {
        assert_len("conv_forward_cpu: bias", bias.len(), g.cout);
        for (j, v) in y.iter_mut().enumerate() {
            *v += bias[j / (oh * ow) % g.cout];
        }
    }
    y
}

/// [`conv_backward_data_cpu`] in f64.
pub fn conv_backward_data_f64(g: &ConvGeom, dy: &[f64], b: usize, h: usize, w: usize, weight: &[f64]) -> Vec<f64> {
    let (oh, ow) = g.out_size(h, w);
    assert_len("conv_backward_data_cpu: dy", dy.len(), b * g.cout * oh * ow);
    assert_len("conv_backward_data_cpu: weight", weight.len(), g.weight_len());
    let mut dx = vec![0f64; b * g.cin * h * w];
    for_each_mac(g, b, h, w, |xi, yi, wi| dx[xi] += dy[yi] * weight[wi]);
    dx
}

/// [`conv_backward_weight_cpu`] in f64.
pub fn conv_backward_weight_f64(g: &ConvGeom, x: &[f64], dy: &[f64], b: usize, h: usize, w: usize) -> (Vec<f64>, Vec<f64>) {
    let (oh, ow) = g.out_size(h, w);
    assert_len("conv_backward_weight_cpu: x", x.len(), b * g.cin * h * w);
    assert_len("conv_backward_weight_cpu: dy", dy.len(), b * g.cout * oh * ow);
    let mut dw = vec![0f64; g.weight_len()];
    for_each_mac(g, b, h, w, |xi, yi, wi| dw[wi] += x[xi] * dy[yi]);
    let mut db = vec![0f64; g.cout];
    for (j, v) in dy.iter().enumerate() {
        db[j / (oh * ow) % g.cout] += v;
    }
    (dw, db)
}

fn widen<T: Real>(v: &[T]) -> Vec<f64> {
    v.iter().map(|&x| x.to_f64()).collect()
}

fn narrow<T: Real>(v: Vec<f64>) -> Vec<T> {
    v.into_iter().map(T::of_f64).collect()
}

/// The forward twin in any precision: summed in f64, rounded once to `T`.
pub fn conv_forward_t<T: Real>(g: &ConvGeom, x: &[T], (b, h, w): (usize, usize, usize), weight: &[T], bias: Option<&[T]>) -> Vec<T> {
    let bias = bias.map(widen);
    narrow(conv_forward_f64(g, &widen(x), b, h, w, &widen(weight), bias.as_deref()))
}

/// The backward twins in any precision (summed in f64): (dx, dw, db) from
/// `dy`, the forward's input `x` and the weight; `(b, h, w)` the input's size.
pub fn conv_backward_t<T: Real>(g: &ConvGeom, x: &[T], dy: &[T], (b, h, w): (usize, usize, usize), weight: &[T]) -> [Vec<T>; 3] {
    let dy64 = widen(dy);
    let dx = conv_backward_data_f64(g, &dy64, b, h, w, &widen(weight));
    let (dw, db) = conv_backward_weight_f64(g, &widen(x), &dy64, b, h, w);
    [narrow(dx), narrow(dw), narrow(db)]
}

/// CPU twin of [`ConvGeom::record_forward`] on dense slices: `x` is `[b, cin, h, w]`,
/// the result `[b, cout, OH, OW]` (summed in f64, rounded once).
pub fn conv_forward_cpu(g: &ConvGeom, x: &[f32], b: usize, h: usize, w: usize, weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    conv_forward_t(g, x, (b, h, w), weight, bias)
}

/// CPU twin of [`ConvGeom::record_backward_data`]: `dy` is `[b, cout, OH, OW]`,
/// `h` x `w` the input size; returns dx `[b, cin, h, w]`.
pub fn conv_backward_data_cpu(g: &ConvGeom, dy: &[f32], b: usize, h: usize, w: usize, weight: &[f32]) -> Vec<f32> {
    narrow(conv_backward_data_f64(g, &widen(dy), b, h, w, &widen(weight)))
}

/// CPU twin of [`ConvGeom::record_backward_weight`]: returns (dw in PyTorch's
/// layout, db = Σ dy per output channel; the latter also for a layer without bias).
pub fn conv_backward_weight_cpu(g: &ConvGeom, x: &[f32], dy: &[f32], b: usize, h: usize, w: usize) -> (Vec<f32>, Vec<f32>) {
    let (dw, db) = conv_backward_weight_f64(g, &widen(x), &widen(dy), b, h, w);
    (narrow(dw), narrow(db))
}
