//! DDL-MVS's refinement head (SPEC 4.2): a mixture-density U-Net on the shared
//! front end's `cat` [16, H, W], with a six-channel output turned into a
//! two-mode Laplacian mixture, an edge map and the mode-selected depth.
//!
//! Skip concatenations are views: the encoder writes `f_i` straight into the
//! first channels of its level's concat buffer and the decoder's transposed
//! conv writes `u_i` into the channels after it, so nothing is copied.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor, KernelSpec, Shader};
use crate::model::refinement::FrontOutputs;
use crate::model::weights::Weights;
use crate::nn::conv::View;
use crate::nn::{Conv2d, ConvKind, GpuConv};

/// A tensor only DDL-MVS checkpoints have; its presence selects this head.
pub const DDL_MARKER: &str = "upsample_net.mlpconv0.conv.weight";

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
    pub fn load(w: &Weights) -> Result<Self> {
        let p = "upsample_net";
        let spec: [(usize, usize, usize, usize); 7] = [
            (16, 16, 3, 1),
            (16, 32, 5, 2),
            (32, 32, 3, 1),
            (32, 64, 5, 2),
            (64, 64, 3, 1),
            (64, 128, 5, 2),
            (128, 128, 3, 1),
        ];
        let enc = spec
            .iter()
            .enumerate()
            .map(|(i, &(ci, co, k, s))| w.conv_bn_relu(&format!("{p}.mlpconv{i}"), ci, co, k, s))
            .collect::<Result<Vec<_>>>()?;
        let dec = vec![
            w.deconv_bn_relu(&format!("{p}.mlpdeconv6"), &format!("{p}.bn64"), 128, 64)?,
            w.deconv_bn_relu(&format!("{p}.mlpdeconv4"), &format!("{p}.bn32"), 128, 32)?,
            w.deconv_bn_relu(&format!("{p}.mlpdeconv3"), &format!("{p}.bn16"), 64, 16)?,
        ];
        let out = w.conv(
            &format!("{p}.mlpconvOut"),
            32,
            6,
            ConvKind::Conv {
                k: 1,
                stride: 1,
                pad: 0,
                dil: 1,
            },
            true,
        )?;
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
        let sizes = [(h, w), (h / 2, w / 2), (h / 4, w / 4), (h / 8, w / 8)];
        let mut x = cat.to_vec();
        let mut skips = Vec::new();
        for (i, c) in self.enc.iter().enumerate() {
            let (ih, iw) = sizes[[0, 0, 1, 1, 2, 2, 3][i]];
            x = c.cpu(&x, ih, iw, Chw, Chw);
            if i % 2 == 0 && i < 6 {
                skips.push(x.clone());
            }
        }
        for (j, c) in self.dec.iter().enumerate() {
            let (ih, iw) = sizes[3 - j];
            let u = c.cpu(&x, ih, iw, Chw, Chw);
            let mut cat = skips[2 - j].clone();
            cat.extend_from_slice(&u);
            x = cat;
        }
        self.out.cpu(&x, h, w, Chw, Chw)
    }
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

    /// Records the U-Net from the front end's concatenation (`up` [8, H, W],
    /// then `image` [8, H, W]) to `Z` [6, H, W] (H, W multiples of 8). The
    /// full-size skip concatenation (f0, u3) also stays two buffers, so a
    /// 1600x1200 view fits WebGPU's 128 MiB binding limit.
    pub fn record_unet(&self, gpu: &Gpu, list: &mut CommandList, up: &GpuTensor, image: &GpuTensor) -> GpuTensor {
        let (h, w) = (up.shape[1], up.shape[2]);
        let lv = [(h, w), (h / 2, w / 2), (h / 4, w / 4), (h / 8, w / 8)];
        let n = |l: usize| lv[l].0 * lv[l].1;
        // Concat buffers per level: (f_l, u_l) with f_l of 16, 32, 64 channels.
        let f0 = gpu.tensor(&[16, h, w]);
        let u3 = gpu.tensor(&[16, h, w]);
        let cat2 = gpu.tensor(&[64, lv[1].0, lv[1].1]);
        let cat1 = gpu.tensor(&[128, lv[2].0, lv[2].1]);
        let t1 = gpu.tensor(&[32, lv[1].0, lv[1].1]);
        let t3 = gpu.tensor(&[64, lv[2].0, lv[2].1]);
        let t5 = gpu.tensor(&[128, lv[3].0, lv[3].1]);
        let f3 = gpu.tensor(&[128, lv[3].0, lv[3].1]);
        let e = &self.enc;
        let rec =
            |list: &mut CommandList, c: &GpuConv, i: View, l: usize, o: View| c.record_labeled(gpu, list, LABEL, i, lv[l].0, lv[l].1, o);
        e[0].record_concat(gpu, list, LABEL, View::chw(up), Some(image), h, w, View::chw(&f0));
        rec(list, &e[1], View::chw(&f0), 0, View::chw(&t1));
        rec(list, &e[2], View::chw(&t1), 1, View::chw(&cat2)); // f1
        rec(list, &e[3], View::chw(&cat2), 1, View::chw(&t3));
        rec(list, &e[4], View::chw(&t3), 2, View::chw(&cat1)); // f2
        rec(list, &e[5], View::chw(&cat1), 2, View::chw(&t5));
        rec(list, &e[6], View::chw(&t5), 3, View::chw(&f3));
        let d = &self.dec;
        rec(list, &d[0], View::chw(&f3), 3, View::chw(&cat1).at(64 * n(2))); // u1
        rec(list, &d[1], View::chw(&cat1), 2, View::chw(&cat2).at(32 * n(1))); // u2
        rec(list, &d[2], View::chw(&cat2), 1, View::chw(&u3)); // u3
        let z = gpu.tensor(&[6, h, w]);
        self.out
            .record_concat(gpu, list, LABEL, View::chw(&f0), Some(&u3), h, w, View::chw(&z));
        z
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
        KernelSpec::new(Shader::DdlOutput).u("H", h).u("W", w),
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
