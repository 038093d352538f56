//! 2-D convolution and transposed convolution (k3, s2, p1, op1), BatchNorm
//! folded, optional ReLU.

use std::sync::{Arc, Mutex};

use crate::gpu::command::Binding;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};

/// Memory layout of a feature map: planar `[C, H, W]` or interleaved `[H, W, C]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    Chw,
    Hwc,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvKind {
    /// Ordinary convolution with kernel k, stride, padding, dilation.
    Conv { k: usize, stride: usize, pad: usize, dil: usize },
    /// ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1): output 2H x 2W.
    Transposed,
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

    pub fn ksize(&self) -> usize {
        match self.kind {
            ConvKind::Conv { k, .. } => k,
            ConvKind::Transposed => 3,
        }
    }

    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        match self.kind {
            ConvKind::Conv { k, stride, pad, dil } => {
                let o = |n: usize| (n + 2 * pad - dil * (k - 1) - 1) / stride + 1;
                (o(h), o(w))
            }
            ConvKind::Transposed => (2 * h, 2 * w),
        }
    }

    pub fn macs(&self, h: usize, w: usize) -> u64 {
        let k2 = (self.ksize() * self.ksize()) as u64;
        match self.kind {
            ConvKind::Conv { .. } => {
                let (oh, ow) = self.out_size(h, w);
                (oh * ow) as u64 * (self.cin * self.cout) as u64 * k2
            }
            ConvKind::Transposed => (h * w) as u64 * (self.cin * self.cout) as u64 * k2,
        }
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

    /// Records the layer on an input of size h x w.
    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, input: View, h: usize, w: usize, output: View) {
        self.record_labeled(gpu, list, "conv", input, h, w, output)
    }

    /// As [`GpuConv::record`], with the timing label `label`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_labeled(&self, gpu: &Gpu, list: &mut CommandList, label: &'static str, input: View, h: usize, w: usize, output: View) {
        self.record_concat(gpu, list, label, input, None, h, w, output)
    }

    /// Records the layer on the channel concatenation of `input` and, when
    /// given, `second` (planar `[C_b, H, W]`, the channels after `input`'s).
    /// The two parts stay separate buffers, each within the binding limit.
    #[allow(clippy::too_many_arguments)]
    pub fn record_concat(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        label: &'static str,
        input: View,
        second: Option<&GpuTensor>,
        h: usize,
        w: usize,
        output: View,
    ) {
        let tiling = super::conv_tune::tiling_for(gpu, self, h, w, input.layout, output.layout);
        self.record_with(gpu, list, label, input, second, (h, w), output, tiling)
    }

    /// [`GpuConv::record_concat`] with a given tiling (the tuner times the
    /// candidates through this).
    #[allow(clippy::too_many_arguments)]
    pub fn record_with(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        label: &'static str,
        input: View,
        second: Option<&GpuTensor>,
        hw: (usize, usize),
        output: View,
        tiling: ConvTiling,
    ) {
        match self.layer.kind {
            ConvKind::Conv { .. } => self.record_direct(gpu, list, label, input, second, hw, output, tiling),
            ConvKind::Transposed => {
                assert!(second.is_none(), "a two-part input is supported by conv2d only");
                self.record_transposed(gpu, list, label, input, hw, output, tiling)
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn record_direct(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        label: &'static str,
        input: View,
        second: Option<&GpuTensor>,
        (h, w): (usize, usize),
        output: View,
        tiling: ConvTiling,
    ) {
        let l = &self.layer;
        let ConvKind::Conv { k, stride, pad, dil } = l.kind else {
            panic!("record_direct: {} is not a direct convolution", l.name)
        };
        let cin_a = match second {
            Some(b) => {
                assert_eq!(b.len(), b.shape[0] * h * w, "second input must be planar [C, H, W]");
                l.cin - b.shape[0]
            }
            None => l.cin,
        };
        let (oh, ow) = l.out_size(h, w);
        let packed = self.pack(gpu, tiling.cob);
        let (out_cs, out_xs) = match output.layout {
            Layout::Chw => (oh * ow, 1),
            Layout::Hwc => (1, l.cout),
        };
        let flags = if l.relu { crate::gpu::unroll::FLAG_RELU } else { 0 };
        let part = |ci0: usize, nci: usize, off: usize, (cs, xs): (usize, usize), acc: bool, flags: u32| {
            KernelSpec::new(Shader::Conv2d)
                .u("CIN", l.cin)
                .u("NCI", nci)
                .u("CI0", ci0)
                .u("COUT", l.cout)
                .u("H", h)
                .u("W", w)
                .u("OH", oh)
                .u("OW", ow)
                .u("P", pad)
                .u("DIL", dil)
                .u("IN_OFF", off)
                .u("IN_CS", cs)
                .u("IN_XS", xs)
                .u("OUT_OFF", output.offset)
                .u("OUT_CS", out_cs)
                .u("OUT_XS", out_xs)
                .u("FLAGS", flags as usize)
                .u("K", k)
                .u("S", stride)
                // dilated layers share one pipeline, the dilation a run-time value
                .u("D", if dil == 1 { 1 } else { 0 })
                .u("COB", tiling.cob)
                .u("PX", tiling.px)
                .b("SG", tiling.sg)
                .b("ACC", acc)
        };
        let in_strides = match input.layout {
            Layout::Chw => (h * w, 1),
            Layout::Hwc => (1, cin_a),
        };
        // a concatenation: raw sums of the first part, then the second part on top
        let mut parts = vec![(
            part(
                0,
                cin_a,
                input.offset,
                in_strides,
                false,
                if second.is_some() { crate::gpu::unroll::FLAG_RAW } else { flags },
            ),
            input.tensor,
            cin_a,
        )];
        if let Some(b) = second {
            parts.push((part(cin_a, l.cin - cin_a, 0, (h * w, 1), true, flags), b, l.cin - cin_a));
        }
        let invocations = ow.div_ceil(tiling.px) * oh;
        for (spec, src, nci) in parts {
            let macs = (oh * ow * nci * l.cout * k * k) as u64;
            packed.push_blocks(gpu, list, label, spec, (src, output.tensor), invocations, macs);
        }
    }

    /// Records the transposed convolution (planar in and out).
    #[allow(clippy::too_many_arguments)]
    fn record_transposed(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        label: &'static str,
        input: View,
        (h, w): (usize, usize),
        output: View,
        tiling: ConvTiling,
    ) {
        let l = &self.layer;
        let packed = self.pack(gpu, tiling.cob);
        assert!(
            input.layout == Layout::Chw && output.layout == Layout::Chw,
            "transposed conv is planar only"
        );
        let spec = KernelSpec::new(Shader::Deconv2d)
            .u("CIN", l.cin)
            .u("COUT", l.cout)
            .u("H", h)
            .u("W", w)
            .u("IN_OFF", input.offset)
            .u("OUT_OFF", output.offset)
            .u("FLAGS", if l.relu { crate::gpu::unroll::FLAG_RELU as usize } else { 0 })
            .u("COB", tiling.cob)
            .u("PX", tiling.px)
            .b("SG", tiling.sg);
        let invocations = h * w.div_ceil(tiling.px);
        packed.push_blocks(gpu, list, label, spec, (input.tensor, output.tensor), invocations, l.macs(h, w));
    }
}

impl Packed {
    /// Records one dispatch of `spec` per block of output channels, reading
    /// `src` and writing `dst` with that block's weights; `macs` is the whole
    /// layer's, shared evenly between the blocks.
    #[allow(clippy::too_many_arguments)]
    fn push_blocks(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        label: &'static str,
        spec: KernelSpec,
        (src, dst): (&GpuTensor, &GpuTensor),
        invocations: usize,
        macs: u64,
    ) {
        // one block of run-time values serves every channel block
        let dims = spec.dims_binding(gpu);
        for b in 0..self.nblocks {
            let weights = Binding {
                buffer: self.buffer.clone(),
                offset: b as u64 * self.stride_bytes,
                size: Some(self.block_bytes),
            };
            let mut bindings = vec![(&src.buffer).into(), (&dst.buffer).into(), weights];
            bindings.extend(dims.clone());
            list.push(label, spec.clone(), bindings, invocations, macs / self.nblocks as u64);
        }
    }
}
