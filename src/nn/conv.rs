//! 2-D convolution and transposed convolution (k3, s2, p1, op1), BatchNorm
//! folded, optional ReLU.

use std::sync::Arc;

use crate::gpu::command::Binding;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec};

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

    /// Output channels per invocation: as many as fit a 64 KiB uniform block.
    fn block_channels(&self) -> usize {
        let k2 = self.ksize() * self.ksize();
        for cob in [16usize, 8, 4] {
            if cob > 4 && self.cout <= cob / 2 {
                continue;
            }
            let vec4s = self.cin * k2 * cob / 4 + 2 * (cob / 4) + 1;
            if vec4s * 16 <= 65536 {
                return cob;
            }
        }
        4
    }

    /// Uploads the weights as uniform blocks for the GPU kernel.
    pub fn to_gpu(&self, gpu: &Gpu) -> GpuConv {
        let cob = self.block_channels();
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
        let buffer = gpu.uniform(bytemuck::cast_slice(&data));
        GpuConv {
            layer: self.clone_shape(),
            cob,
            buffer,
            block_bytes: block_floats as u64 * 4,
            stride_bytes: stride_floats as u64 * 4,
            nblocks,
        }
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

/// A convolution ready to dispatch: its weights in uniform blocks.
pub struct GpuConv {
    /// Shape information (weights not kept on the host).
    pub layer: Conv2d,
    cob: usize,
    buffer: Arc<GpuBuffer>,
    block_bytes: u64,
    stride_bytes: u64,
    nblocks: usize,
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
    /// Output pixels along x per invocation: more pixels share each row load
    /// (lavapipe pays per lane for every storage load). On lavapipe 8 px ran
    /// 1.2-1.4x faster than 4; 12-16 px a little faster still, but their
    /// unrolled bodies took several times longer to compile.
    fn pixels_per_invocation(&self) -> usize {
        std::env::var("DDLMVS_PX")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|p| (1..=16).contains(p))
            .unwrap_or(8)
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
        let l = &self.layer;
        let cin_a = match second {
            Some(b) => {
                assert!(
                    matches!(l.kind, ConvKind::Conv { .. }),
                    "a two-part input is supported by conv2d only"
                );
                assert_eq!(b.len(), b.shape[0] * h * w, "second input must be planar [C, H, W]");
                l.cin - b.shape[0]
            }
            None => l.cin,
        };
        let (oh, ow) = l.out_size(h, w);
        let spec = match l.kind {
            ConvKind::Conv { k, stride, pad, dil } => KernelSpec::new("conv2d")
                .u("CIN", l.cin)
                .u("COUT", l.cout)
                .u("H", h)
                .u("W", w)
                .u("OH", oh)
                .u("OW", ow)
                .u("K", k)
                .u("S", stride)
                .u("P", pad)
                .u("D", dil)
                .u("COB", self.cob)
                .u("PX", self.pixels_per_invocation())
                .b("RELU", l.relu)
                .b("IN_HWC", input.layout == Layout::Hwc)
                .b("OUT_HWC", output.layout == Layout::Hwc)
                .u("IN_OFF", input.offset)
                .u("OUT_OFF", output.offset)
                .u("CIN_A", cin_a),
            ConvKind::Transposed => {
                assert!(
                    input.layout == Layout::Chw && output.layout == Layout::Chw,
                    "transposed conv is planar only"
                );
                KernelSpec::new("deconv2d")
                    .u("CIN", l.cin)
                    .u("COUT", l.cout)
                    .u("H", h)
                    .u("W", w)
                    .u("COB", self.cob)
                    .b("RELU", l.relu)
                    .u("IN_OFF", input.offset)
                    .u("OUT_OFF", output.offset)
            }
        };
        let invocations = match l.kind {
            ConvKind::Conv { .. } => ow.div_ceil(self.pixels_per_invocation()) * oh,
            ConvKind::Transposed => h * w.div_ceil(crate::gpu::unroll::DECONV_PX as usize),
        };
        let macs_per_block = l.macs(h, w) / self.nblocks as u64;
        // one block of run-time shape values serves every channel block
        let dims = spec.dims_binding(gpu);
        for b in 0..self.nblocks {
            let weights = Binding {
                buffer: self.buffer.clone(),
                offset: b as u64 * self.stride_bytes,
                size: Some(self.block_bytes),
            };
            let mut bindings = vec![(&input.tensor.buffer).into(), (&output.tensor.buffer).into(), weights];
            if let ConvKind::Conv { .. } = l.kind {
                // without a second part, `input` is bound again and never read there
                bindings.push((&second.unwrap_or(input.tensor).buffer).into());
            }
            bindings.extend(dims.clone());
            list.push(label, spec.clone(), bindings, invocations, macs_per_block);
        }
    }
}
