//! 2-D convolution and transposed convolution (k3, s2, p1, op1), BatchNorm
//! folded, optional ReLU.

use std::sync::{Arc, Mutex};

use crate::gpu::buffer::Binding;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};

/// Memory layout of a feature map: planar `[C, H, W]` or interleaved `[H, W, C]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    Chw,
    Hwc,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ConvKind {
    /// Ordinary convolution with kernel k, stride, padding, dilation.
    Conv { k: usize, stride: usize, pad: usize, dil: usize },
    /// ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1): output 2H x 2W.
    Transposed,
}

impl ConvKind {
    /// Kernel size (3 for the transposed convolution).
    pub fn ksize(&self) -> usize {
        match *self {
            ConvKind::Conv { k, .. } => k,
            ConvKind::Transposed => 3,
        }
    }
}

/// The shape of one convolution layer: channels and kind (kernel, stride,
/// padding, dilation, or the transposed form). Inference ([`Conv2d`]),
/// training ([`crate::nn::conv_train::ConvGeom`]) and the tuner
/// ([`crate::nn::conv_tune`]) all take their sizes and costs from here.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConvShape {
    pub cin: usize,
    pub cout: usize,
    pub kind: ConvKind,
}

/// What has a convolution's shape (the inference layer [`Conv2d`], the training
/// geometry [`crate::nn::conv_train::ConvGeom`]): the measures that follow from
/// it, written once.
pub trait Shaped {
    /// Channels and kind.
    fn shape(&self) -> ConvShape;

    /// Kernel size (3 for the transposed convolution).
    fn ksize(&self) -> usize {
        self.shape().ksize()
    }

    /// Output size for an input of `h` x `w`; panics when the kernel does not
    /// fit the padded input.
    fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        self.shape().out_size(h, w)
    }

    /// Elements of the weight tensor (either layout).
    fn weight_len(&self) -> usize {
        self.shape().weight_len()
    }
}

impl Shaped for Conv2d {
    fn shape(&self) -> ConvShape {
        ConvShape::new(self.cin, self.cout, self.kind)
    }
}

impl ConvShape {
    pub fn new(cin: usize, cout: usize, kind: ConvKind) -> Self {
        ConvShape { cin, cout, kind }
    }

    pub fn ksize(&self) -> usize {
        self.kind.ksize()
    }

    /// Output size for an input of `h` x `w`. Panics when the kernel does
    /// not fit the padded input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        match self.kind {
            ConvKind::Conv { k, stride, pad, dil } => {
                let span = dil * (k - 1) + 1;
                assert!(
                    stride > 0 && h + 2 * pad >= span && w + 2 * pad >= span,
                    "convolution k{k} s{stride} p{pad} d{dil} does not fit a {h}x{w} input"
                );
                ((h + 2 * pad - span) / stride + 1, (w + 2 * pad - span) / stride + 1)
            }
            ConvKind::Transposed => (2 * h, 2 * w),
        }
    }

    /// Elements of the weight tensor.
    pub fn weight_len(&self) -> usize {
        self.cin * self.cout * self.ksize() * self.ksize()
    }

    /// Multiply-accumulates of one pass (forward, backward data or backward
    /// weight: they are the same) on `batch` inputs of `h` x `w`. FLOPs = 2 MACs.
    pub fn macs(&self, batch: usize, h: usize, w: usize) -> u64 {
        let pixels = match self.kind {
            ConvKind::Conv { .. } => {
                let (oh, ow) = self.out_size(h, w);
                oh * ow
            }
            ConvKind::Transposed => h * w,
        };
        (batch * pixels) as u64 * self.weight_len() as u64
    }

    /// The geometry and channels as the tuner's key names them
    /// (`conv k3 s1 p1 d1 16>32`, `deconv k3 s2 64>32`).
    pub fn key(&self) -> String {
        let geom = match self.kind {
            ConvKind::Conv { k, stride, pad, dil } => format!("conv k{k} s{stride} p{pad} d{dil}"),
            ConvKind::Transposed => "deconv k3 s2".to_string(),
        };
        format!("{geom} {}>{}", self.cin, self.cout)
    }
}

/// A convolution layer: `y = act(conv(x) * scale + shift)` per output channel.
/// `weight` is `[cout][cin][k][k]` for both kinds (transposed weights are
/// re-ordered from PyTorch's `[in][out][k][k]` on construction). BatchNorm is
/// kept as (scale, shift) after the accumulation, as PyTorch evaluates it,
/// rather than multiplied into the weights: the rounding then matches.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub name: String,
    pub cin: usize,
    pub cout: usize,
    pub kind: ConvKind,
    pub relu: bool,
    pub weight: Vec<f32>,
    /// Per-channel multiplier after accumulation (BatchNorm; 1 otherwise).
    pub scale: Vec<f32>,
    /// Per-channel offset (conv bias or BatchNorm shift).
    pub bias: Vec<f32>,
}

impl Conv2d {
    /// A layer without BatchNorm (scale 1).
    pub fn new(name: &str, cin: usize, cout: usize, kind: ConvKind, relu: bool, weight: Vec<f32>, bias: Vec<f32>) -> Self {
        Conv2d {
            name: name.to_string(),
            cin,
            cout,
            kind,
            relu,
            weight,
            scale: vec![1.0; cout],
            bias,
        }
    }

    /// The layer restricted to output channels `range` (same arithmetic per channel).
    pub fn output_channels(&self, range: std::ops::Range<usize>) -> Conv2d {
        let per = self.cin * self.ksize() * self.ksize();
        Conv2d {
            name: format!("{}[{}..{}]", self.name, range.start, range.end),
            cout: range.len(),
            weight: self.weight[range.start * per..range.end * per].to_vec(),
            scale: self.scale[range.clone()].to_vec(),
            bias: self.bias[range].to_vec(),
            ..*self
        }
    }

    /// Multiply-accumulates on one `h` x `w` input.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        self.shape().macs(1, h, w)
    }

    /// Folds an eval-mode BatchNorm `y = (x - mean) / sqrt(var + 1e-5) * gamma + beta`
    /// into (scale, shift), with PyTorch's arithmetic: `a = gamma * (1 / sqrt(var + eps))`,
    /// `b = fma(-mean, a, beta)`, `y = fma(x, a, b)`. The layer must have no bias.
    pub fn fold_batchnorm(&mut self, gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32]) {
        for o in 0..self.cout {
            let a = gamma[o] * (1.0 / (var[o] + 1e-5).sqrt());
            self.scale[o] = a;
            self.bias[o] += (-mean[o]).mul_add(a, beta[o]);
        }
    }

    /// Reference implementation on the CPU.
    pub fn cpu(&self, x: &[f32], h: usize, w: usize, lin: Layout, lout: Layout) -> Vec<f32> {
        let (oh, ow) = self.out_size(h, w);
        let ks = self.ksize();
        let at = |c: usize, y: usize, xx: usize| match lin {
            Layout::Chw => x[(c * h + y) * w + xx],
            Layout::Hwc => x[(y * w + xx) * self.cin + c],
        };
        let mut out = vec![0f32; self.cout * oh * ow];
        for o in 0..self.cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0f64;
                    for c in 0..self.cin {
                        for ky in 0..ks {
                            for kx in 0..ks {
                                let src = match self.kind {
                                    ConvKind::Conv { stride, pad, dil, .. } => {
                                        let iy = (oy * stride + ky * dil) as isize - pad as isize;
                                        let ix = (ox * stride + kx * dil) as isize - pad as isize;
                                        (iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w).then_some((iy as usize, ix as usize))
                                    }
                                    ConvKind::Transposed => {
                                        let ty = oy as isize + 1 - ky as isize;
                                        let tx = ox as isize + 1 - kx as isize;
                                        (ty >= 0
                                            && tx >= 0
                                            && ty % 2 == 0
                                            && tx % 2 == 0
                                            && ((ty / 2) as usize) < h
                                            && ((tx / 2) as usize) < w)
                                            .then_some(((ty / 2) as usize, (tx / 2) as usize))
                                    }
                                };
                                if let Some((iy, ix)) = src {
                                    acc += at(c, iy, ix) as f64 * self.weight[((o * self.cin + c) * ks + ky) * ks + kx] as f64;
                                }
                            }
                        }
                    }
                    let mut v = (acc as f32).mul_add(self.scale[o], self.bias[o]);
                    if self.relu {
                        v = v.max(0.0);
                    }
                    let idx = match lout {
                        Layout::Chw => (o * oh + oy) * ow + ox,
                        Layout::Hwc => (oy * ow + ox) * self.cout + o,
                    };
                    out[idx] = v;
                }
            }
        }
        out
    }

    /// Packs the weights in blocks of `cob` output channels, each block
    /// `[cin][k][k][cob / 4]` vec4, then scale, shift and the block's first
    /// channel, blocks `stride` floats apart (256-byte aligned). Returns the
    /// data, the floats per block and the stride.
    fn pack_blocks(&self, cob: usize) -> (Vec<f32>, usize, usize) {
        let k2 = self.ksize() * self.ksize();
        let nblocks = self.cout.div_ceil(cob);
        let block_floats = (self.cin * k2 * cob / 4 + 2 * (cob / 4) + 1) * 4;
        let stride_floats = (block_floats * 4).div_ceil(256) * 256 / 4;
        let mut data = vec![0f32; stride_floats * nblocks];
        for b in 0..nblocks {
            let blk = &mut data[b * stride_floats..];
            let co0 = b * cob;
            for ci in 0..self.cin {
                for kk in 0..k2 {
                    for j in 0..cob {
                        let co = co0 + j;
                        if co < self.cout {
                            blk[(ci * k2 + kk) * cob + j] = self.weight[(co * self.cin + ci) * k2 + kk];
                        }
                    }
                }
            }
            let nw = self.cin * k2 * cob;
            for j in 0..cob {
                if co0 + j < self.cout {
                    blk[nw + j] = self.scale[co0 + j];
                    blk[nw + cob + j] = self.bias[co0 + j];
                }
            }
            blk[nw + 2 * cob] = f32::from_bits(co0 as u32);
        }
        (data, block_floats, stride_floats)
    }

    /// Uploads the weights for the GPU kernels.
    pub fn to_gpu(&self, gpu: &Gpu) -> GpuConv {
        let c = GpuConv {
            layer: self.clone_shape(),
            host: Arc::new(self.clone()),
            packed: Mutex::default(),
        };
        // the default packing now; the tuner may add others on first use
        c.pack(gpu, ConvTiling::default_for(gpu, self).cob);
        c
    }

    fn clone_shape(&self) -> Conv2d {
        Conv2d {
            weight: Vec::new(),
            scale: Vec::new(),
            bias: Vec::new(),
            name: self.name.clone(),
            ..*self
        }
    }
}

/// One packing of a layer's weights: blocks of `cob` output channels.
#[derive(Clone)]
struct Packed {
    cob: usize,
    buffer: Arc<GpuBuffer>,
    block_bytes: u64,
    stride_bytes: u64,
    nblocks: usize,
}

/// How a direct convolution is cut into invocations: `px` output pixels of a
/// row times `cob` output channels each, weights shared through subgroups
/// (`sg`) or loaded by every invocation. Chosen per layer shape by the tuner
/// (src/nn/conv_tune.rs), else [`ConvTiling::default_for`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConvTiling {
    pub px: usize,
    pub cob: usize,
    pub sg: bool,
}

impl ConvTiling {
    /// The tiling used when the tuner has not measured a layer: 16 channels
    /// (8 for layers of at most 8 outputs) times 8 pixels, 4 for strided and
    /// transposed layers (whose rows of input per pixel are longer, and which
    /// `ddlmvs tune` found 1.1-1.7x faster so on lavapipe); weights shared
    /// through subgroups where the device has them. `DDLMVS_PX` overrides the
    /// pixels (2, 4, 8 or 16).
    pub fn default_for(gpu: &Gpu, layer: &Conv2d) -> ConvTiling {
        let strided = !matches!(layer.kind, ConvKind::Conv { stride: 1, .. });
        let px = std::env::var("DDLMVS_PX")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|p| [2, 4, 8, 16].contains(p))
            .unwrap_or(if strided { 4 } else { 8 });
        ConvTiling {
            px,
            cob: if layer.cout <= 8 { 8 } else { 16 },
            sg: gpu.subgroups(),
        }
    }
}

/// A convolution ready to dispatch: its weights packed on the GPU.
pub struct GpuConv {
    /// Shape information (weights not kept here; see `host`).
    pub layer: Conv2d,
    /// The weights, for packing them for another tiling.
    host: Arc<Conv2d>,
    /// Packings by channels per block.
    packed: Mutex<Vec<Packed>>,
}

/// Where a layer reads or writes: a tensor, an element offset and a layout.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub tensor: &'a GpuTensor,
    pub offset: usize,
    pub layout: Layout,
}

impl<'a> View<'a> {
    pub fn chw(t: &'a GpuTensor) -> Self {
        View {
            tensor: t,
            offset: 0,
            layout: Layout::Chw,
        }
    }
    pub fn hwc(t: &'a GpuTensor) -> Self {
        View {
            tensor: t,
            offset: 0,
            layout: Layout::Hwc,
        }
    }
    pub fn at(self, offset: usize) -> Self {
        View { offset, ..self }
    }
}

impl GpuConv {
    /// The weights packed in blocks of `cob` channels, uploaded on first use.
    fn pack(&self, gpu: &Gpu, cob: usize) -> Packed {
        let mut packed = self.packed.lock().unwrap();
        if let Some(p) = packed.iter().find(|p| p.cob == cob) {
            return p.clone();
        }
        let (data, block_floats, stride_floats) = self.host.pack_blocks(cob);
        let bytes: &[u8] = bytemuck::cast_slice(&data);
        let buffer = gpu.storage(bytes);
        let p = Packed {
            cob,
            buffer,
            block_bytes: block_floats as u64 * 4,
            stride_bytes: stride_floats as u64 * 4,
            nblocks: self.layer.cout.div_ceil(cob),
        };
        packed.push(p.clone());
        p
    }

    /// [`GpuConv::record_call`] with a given tiling (the tuner times the
    /// candidates through this).
    pub fn record_with(&self, gpu: &Gpu, list: &mut CommandList, call: ConvCall, tiling: ConvTiling) {
        match self.layer.kind {
            ConvKind::Conv { .. } => self.record_direct(gpu, list, call, tiling),
            ConvKind::Transposed => {
                assert!(call.second.is_none(), "a two-part input is supported by conv2d only");
                self.record_transposed(gpu, list, call, tiling)
            }
        }
    }

    /// The `conv2d` kernel for one part of the input: `part.nci` channels from
    /// channel `part.ci0` on, read from `part.offset` with `part.strides`.
    fn direct_spec(&self, call: &ConvCall, tiling: ConvTiling, part: InputPart) -> KernelSpec {
        let l = &self.layer;
        let ConvKind::Conv { k, stride, pad, dil } = l.kind else {
            panic!("record_direct: {} is not a direct convolution", l.name)
        };
        let (h, w) = call.hw;
        let (oh, ow) = l.out_size(h, w);
        let (out_cs, out_xs) = match call.output.layout {
            Layout::Chw => (oh * ow, 1),
            Layout::Hwc => (1, l.cout),
        };
        KernelSpec::new(Shader::Conv2d)
            .u("CIN", l.cin)
            .u("NCI", part.nci)
            .u("CI0", part.ci0)
            .u("COUT", l.cout)
            .plane(h, w)
            .u("OH", oh)
            .u("OW", ow)
            .u("P", pad)
            .u("DIL", dil)
            .u("IN_OFF", part.offset)
            .u("IN_CS", part.strides.0)
            .u("IN_XS", part.strides.1)
            .u("OUT_OFF", call.output.offset)
            .u("OUT_CS", out_cs)
            .u("OUT_XS", out_xs)
            .u("FLAGS", part.flags as usize)
            .u("K", k)
            .u("S", stride)
            // dilated layers share one pipeline, the dilation a run-time value
            .u("D", if dil == 1 { 1 } else { 0 })
            .u("COB", tiling.cob)
            .u("PX", tiling.px)
            .b("SG", tiling.sg)
            .b("ACC", part.accumulate)
    }

    fn record_direct(&self, gpu: &Gpu, list: &mut CommandList, call: ConvCall, tiling: ConvTiling) {
        let l = &self.layer;
        let (h, w) = call.hw;
        let cin_a = match call.second {
            Some(b) => {
                assert_eq!(b.len(), b.shape[0] * h * w, "second input must be planar [C, H, W]");
                l.cin - b.shape[0]
            }
            None => l.cin,
        };
        let (oh, ow) = l.out_size(h, w);
        let packed = self.pack(gpu, tiling.cob);
        let flags = if l.relu { crate::gpu::unroll::FLAG_RELU } else { 0 };
        let first = InputPart {
            ci0: 0,
            nci: cin_a,
            offset: call.input.offset,
            strides: match call.input.layout {
                Layout::Chw => (h * w, 1),
                Layout::Hwc => (1, cin_a),
            },
            accumulate: false,
            // a concatenation: raw sums of the first part, then the second part on top
            flags: if call.second.is_some() {
                crate::gpu::unroll::FLAG_RAW
            } else {
                flags
            },
        };
        let mut parts = vec![(first, call.input.tensor)];
        if let Some(b) = call.second {
            let second = InputPart {
                ci0: cin_a,
                nci: l.cin - cin_a,
                offset: 0,
                strides: (h * w, 1),
                accumulate: true,
                flags,
            };
            parts.push((second, b));
        }
        for (part, src) in parts {
            packed.push_blocks(
                gpu,
                list,
                BlockDispatch {
                    label: call.label,
                    spec: self.direct_spec(&call, tiling, part),
                    src,
                    dst: call.output.tensor,
                    invocations: ow.div_ceil(tiling.px) * oh,
                    macs: (oh * ow * part.nci * l.cout * l.ksize() * l.ksize()) as u64,
                },
            );
        }
    }

    /// Records the transposed convolution (planar in and out).
    fn record_transposed(&self, gpu: &Gpu, list: &mut CommandList, call: ConvCall, tiling: ConvTiling) {
        let l = &self.layer;
        let (h, w) = call.hw;
        let packed = self.pack(gpu, tiling.cob);
        assert!(
            call.input.layout == Layout::Chw && call.output.layout == Layout::Chw,
            "transposed conv is planar only"
        );
        let spec = KernelSpec::new(Shader::Deconv2d)
            .u("CIN", l.cin)
            .u("COUT", l.cout)
            .plane(h, w)
            .u("IN_OFF", call.input.offset)
            .u("OUT_OFF", call.output.offset)
            .u("FLAGS", if l.relu { crate::gpu::unroll::FLAG_RELU as usize } else { 0 })
            .u("COB", tiling.cob)
            .u("PX", tiling.px)
            .b("SG", tiling.sg);
        let dispatch = BlockDispatch {
            label: call.label,
            spec,
            src: call.input.tensor,
            dst: call.output.tensor,
            invocations: h * w.div_ceil(tiling.px),
            macs: l.macs(h, w),
        };
        packed.push_blocks(gpu, list, dispatch);
    }
}

/// One recording of a layer: where it reads, the input size and where it writes.
#[derive(Clone, Copy)]
pub struct ConvCall<'a> {
    /// Timing label of the dispatches.
    pub label: &'static str,
    pub input: View<'a>,
    /// When given, the input is the channel concatenation of `input` and this
    /// planar `[C_b, H, W]` tensor (its channels after `input`'s). The two
    /// parts stay separate buffers, each within the binding limit.
    pub second: Option<&'a GpuTensor>,
    /// Input size (h, w).
    pub hw: (usize, usize),
    pub output: View<'a>,
}

impl<'a> ConvCall<'a> {
    /// A one-part input of size `hw`, labelled "conv".
    pub fn new(input: View<'a>, hw: (usize, usize), output: View<'a>) -> Self {
        ConvCall {
            label: "conv",
            input,
            second: None,
            hw,
            output,
        }
    }

    pub fn labeled(self, label: &'static str) -> Self {
        ConvCall { label, ..self }
    }
}

/// One part of a direct convolution's input (see [`GpuConv::direct_spec`]).
#[derive(Clone, Copy)]
struct InputPart {
    ci0: usize,
    nci: usize,
    offset: usize,
    /// (channel stride, column stride) in elements.
    strides: (usize, usize),
    accumulate: bool,
    flags: u32,
}

/// One kernel run over every block of output channels.
struct BlockDispatch<'a> {
    label: &'static str,
    spec: KernelSpec,
    src: &'a GpuTensor,
    dst: &'a GpuTensor,
    invocations: usize,
    /// The whole layer's, shared evenly between the blocks.
    macs: u64,
}

impl Packed {
    /// Records one dispatch of `d.spec` per block of output channels, reading
    /// `d.src` and writing `d.dst` with that block's weights.
    fn push_blocks(&self, gpu: &Gpu, list: &mut CommandList, d: BlockDispatch) {
        // one block of run-time values serves every channel block
        let dims = gpu.dims_uniform(&d.spec);
        for b in 0..self.nblocks {
            let weights = Binding {
                buffer: self.buffer.clone(),
                offset: b as u64 * self.stride_bytes,
                size: Some(self.block_bytes),
            };
            let mut bindings = vec![(&d.src.buffer).into(), (&d.dst.buffer).into(), weights];
            bindings.extend(dims.clone());
            list.push(d.label, d.spec.clone(), bindings, d.invocations, d.macs / self.nblocks as u64);
        }
    }
}
