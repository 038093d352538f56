//! DDL-MVS's refinement head (SPEC 4.2): a mixture-density U-Net on the shared
//! front end's `cat` [16, H, W], with a six-channel output turned into a
//! two-mode Laplacian mixture, an edge map and the mode-selected depth.
//!
//! The layers are described once, in [`HEAD_LAYERS`] (src/model/head_layers.rs:
//! names, shapes, BatchNorms and the skip wiring); the inference layers here, the
//! shared front end (refinement.rs), the initialiser and both training graphs read
//! them from it.
//!
//! Skip concatenations are views: the encoder writes `f_i` straight into the
//! first channels of its level's concat buffer and the decoder's transposed
//! conv writes `u_i` into the channels after it, so nothing is copied.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};
use crate::model::refinement::FrontOutputs;
use crate::model::weights::Weights;
use crate::nn::Shaped;
use crate::nn::conv::{ConvCall, View};
use crate::nn::{Conv2d, GpuConv};

pub use crate::model::head_layers::*;

/// Channel order of [`MixtureTensors::mixture`], under the reference's names.
pub const MIXTURE_CHANNELS: [&str; 6] = ["mu0", "mu1", "sigma0", "sigma1", "pi0", "edge"];

/// Timing label of every dispatch of the head (front end excluded).
pub const LABEL: &str = "ddl_head";

/// The head's layers with their folded parameters, on the host.
#[derive(Clone, Debug)]
pub struct DdlLayers {
    /// mlpconv0..6.
    pub enc: Vec<Conv2d>,
    /// mlpdeconv6 + bn64, mlpdeconv4 + bn32, mlpdeconv3 + bn16 (each with ReLU).
    pub dec: Vec<Conv2d>,
    /// mlpconvOut, 1x1 with bias, 32 -> 6.
    pub out: Conv2d,
}

impl DdlLayers {
    /// The U-Net's layers ([`UNET`]) from `w`, checking every tensor's name and shape.
    pub fn load(w: &Weights) -> Result<Self> {
        let (mut enc, mut dec, mut out) = (Vec::new(), Vec::new(), None);
        for l in UNET {
            let c = l.load(w)?;
            match l.op {
                LayerOp::ConvBn => enc.push(c),
                LayerOp::DeconvBn => dec.push(c),
                LayerOp::ConvBias => out = Some(c),
            }
        }
        let out = out.expect("the U-Net ends in its output convolution");
        Ok(DdlLayers { enc, dec, out })
    }

    /// Multiply-accumulates of the head (after the front end) on an H x W view.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        let mut m = 0;
        let (mut ch, mut cw) = (h, w);
        for c in &self.enc {
            m += c.macs(ch, cw);
            (ch, cw) = c.out_size(ch, cw);
        }
        for c in &self.dec {
            m += c.macs(ch, cw);
            (ch, cw) = c.out_size(ch, cw);
        }
        m + self.out.macs(h, w)
    }

    /// CPU reference of the U-Net: `cat` [16, H, W] to `Z` [6, H, W].
    pub fn cpu(&self, cat: &[f32], h: usize, w: usize) -> Vec<f32> {
        use crate::nn::Layout::Chw;
        let convs: Vec<&Conv2d> = self.enc.iter().chain(&self.dec).chain([&self.out]).collect();
        let outer = |_: LayerInput| ChwMap { data: cat.to_vec(), h, w };
        let apply = |i: usize, _: &HeadLayer, x: &ChwMap| {
            let (oh, ow) = convs[i].out_size(x.h, x.w);
            ChwMap {
                data: convs[i].cpu(&x.data, x.h, x.w, Chw, Chw),
                h: oh,
                w: ow,
            }
        };
        let concat = |parts: &[&ChwMap]| ChwMap {
            data: parts.iter().flat_map(|p| p.data.iter().copied()).collect(),
            ..*parts[0]
        };
        let mut outs = evaluate(UNET, outer, apply, concat);
        outs.pop().expect("the U-Net has layers").data
    }
}

/// One [C, H, W] map of [`DdlLayers::cpu`].
struct ChwMap {
    data: Vec<f32>,
    h: usize,
    w: usize,
}

/// The head on the device.
pub struct DdlHead {
    enc: Vec<GpuConv>,
    dec: Vec<GpuConv>,
    out: GpuConv,
    macs_per_pixel: f64,
}

/// The head's results on the device, full size.
pub struct MixtureTensors {
    /// Refined depth [H, W] (metric).
    pub depth: GpuTensor,
    /// [6, H, W] in the order of [`MIXTURE_CHANNELS`]; mu0 / mu1 metric mode centres,
    /// sigma0 / sigma1 metric.
    pub mixture: GpuTensor,
    /// [H, W], 1 where mode 0 was chosen (the reference's `mode_mask`).
    pub mode: GpuTensor,
}

impl DdlHead {
    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        Ok(Self::from_layers(&DdlLayers::load(w)?, gpu))
    }

    pub fn from_layers(l: &DdlLayers, gpu: &Gpu) -> Self {
        DdlHead {
            enc: l.enc.iter().map(|c| c.to_gpu(gpu)).collect(),
            dec: l.dec.iter().map(|c| c.to_gpu(gpu)).collect(),
            out: l.out.to_gpu(gpu),
            macs_per_pixel: l.macs(64, 64) as f64 / 4096.0,
        }
    }

    /// Multiply-accumulates on an H x W view.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        (self.macs_per_pixel * (h * w) as f64).round() as u64
    }

    /// Records the U-Net ([`UNET`] along the table's wiring) from the front end's
    /// concatenation (`up` [8, H, W], then `image` [8, H, W]) to `Z` [6, H, W]
    /// (H, W multiples of 8). The full-size skip concatenation (f0, u3) also
    /// stays two buffers, so a 1600x1200 view fits WebGPU's 128 MiB binding limit.
    pub fn record_unet(&self, gpu: &Gpu, list: &mut CommandList, up: &GpuTensor, image: &GpuTensor) -> GpuTensor {
        let (h, w) = (up.shape[1], up.shape[2]);
        // full-size concatenations keep one buffer per part, the others are one buffer
        let whole = CONCATS.map(|c| (c.scale > 1).then(|| gpu.tensor(&[c.channels, h / c.scale, w / c.scale])));
        let mut parts: [Vec<(usize, GpuTensor)>; 4] = Default::default();
        parts[0] = vec![(0, up.clone()), (8, image.clone())];
        let convs = self.enc.iter().chain(&self.dec).chain([&self.out]);
        // each layer's output: its tensor, the element offset in it, and the plane's size
        let mut outs: Vec<(GpuTensor, usize, (usize, usize))> = Vec::new();
        for (l, c) in UNET.iter().zip(convs) {
            let (x, off, second, (ih, iw)) = match l.input {
                LayerInput::Prev => {
                    let (t, off, size) = outs.last().expect("a layer before");
                    (t.clone(), *off, None, *size)
                }
                LayerInput::Concat(k) => match &whole[k.0] {
                    Some(t) => (t.clone(), 0, None, (t.shape[1], t.shape[2])),
                    None => {
                        parts[k.0].sort_by_key(|p| p.0);
                        let [(_, a), (_, b)] = &parts[k.0][..] else {
                            panic!("a full-size concatenation of the head has two parts")
                        };
                        (a.clone(), 0, Some(b.clone()), (a.shape[1], a.shape[2]))
                    }
                },
                LayerInput::Image | LayerInput::DepthNorm => unreachable!("the U-Net reads the front end's concatenation"),
            };
            let (oh, ow) = l.geom().out_size(ih, iw);
            let y = match l.output {
                LayerOutput::Concat(k, start) => match &whole[k.0] {
                    Some(t) => (t.clone(), start * oh * ow, (oh, ow)),
                    None => {
                        let t = gpu.tensor(&[l.cout, oh, ow]);
                        parts[k.0].push((start, t.clone()));
                        (t, 0, (oh, ow))
                    }
                },
                LayerOutput::Own => (gpu.tensor(&[l.cout, oh, ow]), 0, (oh, ow)),
            };
            let out = View::chw(&y.0).at(y.1);
            let call = ConvCall {
                label: LABEL,
                input: View::chw(&x).at(off),
                second: second.as_ref(),
                hw: (ih, iw),
                output: out,
            };
            c.record_call(gpu, list, call);
            outs.push(y);
        }
        outs.pop().expect("the U-Net has layers").0
    }

    /// Records the whole head after the front end.
    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, front: &FrontOutputs, range: &Arc<GpuBuffer>) -> MixtureTensors {
        let z = self.record_unet(gpu, list, &front.up, &front.image);
        let (h, w) = (z.shape[1], z.shape[2]);
        let out = MixtureTensors {
            depth: gpu.tensor(&[h, w]),
            mixture: gpu.tensor(&[6, h, w]),
            mode: gpu.tensor(&[h, w]),
        };
        record_output(gpu, list, range, &front.depth_norm, &z, &out);
        out
    }
}

/// Records the output kernel: `Z` [6, H, W] and `Dn` [H/2, W/2] into `out`.
/// `range` is the uniform (dmin, dmax - dmin).
pub fn record_output(
    gpu: &Gpu,
    list: &mut CommandList,
    range: &Arc<GpuBuffer>,
    depth_norm: &GpuTensor,
    z: &GpuTensor,
    out: &MixtureTensors,
) {
    let (h, w) = (z.shape[1], z.shape[2]);
    list.push_shaped(
        gpu,
        LABEL,
        KernelSpec::new(Shader::DdlOutput).plane(h, w),
        vec![
            range.into(),
            (&depth_norm.buffer).into(),
            (&z.buffer).into(),
            (&out.depth.buffer).into(),
            (&out.mixture.buffer).into(),
            (&out.mode.buffer).into(),
        ],
        h * w,
        0,
    );
}

/// The output activations on the host, as `record_output` computes them.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputMaps {
    pub depth: Vec<f32>,
    /// [6, H, W] in the order of [`MIXTURE_CHANNELS`].
    pub mixture: Vec<f32>,
    pub mode: Vec<f32>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// CPU twin of the `ddl_output` kernel.
pub fn output_cpu(z: &[f32], depth_norm: &[f32], h: usize, w: usize, dmin: f32, range: f32) -> OutputMaps {
    let n = h * w;
    assert_eq!(z.len(), 6 * n, "Z must be [6, H, W]");
    assert_eq!(depth_norm.len(), n / 4, "Dn must be [H/2, W/2]");
    let mut o = OutputMaps {
        depth: vec![0.0; n],
        mixture: vec![0.0; 6 * n],
        mode: vec![0.0; n],
    };
    for i in 0..n {
        let (y, x) = (i / w, i % w);
        let up = depth_norm[(y / 2) * (w / 2) + x / 2];
        let mu0 = z[i].tanh();
        let mu1 = z[n + i].tanh();
        let s0 = sigmoid(z[2 * n + i]).clamp(0.01, 1.0) * range;
        let s1 = sigmoid(z[3 * n + i]).clamp(0.01, 1.0) * range;
        let pi0 = sigmoid(z[4 * n + i]);
        let edge = sigmoid(z[5 * n + i]);
        let m0 = pi0 / s0 > (1.0 - pi0) / s1;
        let c0 = (up + mu0) * range + dmin;
        let c1 = (up + mu1) * range + dmin;
        o.depth[i] = if m0 { c0 } else { c1 };
        for (k, v) in [c0, c1, s0, s1, pi0, edge].into_iter().enumerate() {
            o.mixture[k * n + i] = v;
        }
        o.mode[i] = if m0 { 1.0 } else { 0.0 };
    }
    o
}
