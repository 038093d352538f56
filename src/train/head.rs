//! The DDL head's training graph: the refinement front end and the U-Net of
//! SPEC 4 / 4.2 in train mode (BatchNorm with batch statistics), the mixture
//! activations, the four losses of SPEC 7 and the backward pass to every
//! parameter, recorded once as one command list and replayed every step.
//!
//! Parameters live on the device in two flat buffers: the learnable ones
//! (one [`ParamSlice`] per PyTorch tensor, so the optimizer is one dispatch)
//! and BatchNorm's running statistics. Gradients have the learnable layout.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, Shader};
use crate::nn::ConvKind;
use crate::nn::batchnorm::{BnParams, BnStats, record_bn_backward, record_bn_forward_train};
use crate::nn::conv_train::{ConvGeom, record_conv_backward_data, record_conv_backward_weight, record_conv_forward};
use crate::nn::fmap::{Fmap, ParamSlice, Params};
use crate::nn::mixture::{record_mixture_backward, record_mixture_forward};
use crate::nn::reduce::record_fill;
use crate::tensor::HostTensor;
use crate::train::init::{TensorRole, head_tensors};
use crate::train::loss::{LossConfig, LossMaps, record_loss};

/// Timing labels of the training step's parts.
pub const FORWARD: &str = "train_forward";
pub const LOSS: &str = "train_loss";
pub const BACKWARD: &str = "train_backward";

/// Names of the mixture output channels of the training graph, in order
/// (the reference's `train.output.*` names; channel 7 is the mode mask).
pub const OUTPUT_CHANNELS: [&str; 7] = ["depth", "mu0", "mu1", "sigma0", "sigma1", "pi0", "edge"];

/// Where one tensor of the head lives on the device.
#[derive(Clone, Debug)]
pub struct ParamEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub role: TensorRole,
    /// Element offset in [`HeadParams::params`] (learnable) or [`HeadParams::stats`].
    pub offset: usize,
}

impl ParamEntry {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn learnable(&self) -> bool {
        self.role.is_learnable()
    }
}

/// The head's tensors on the device: learnable parameters, their gradients,
/// and BatchNorm's running statistics.
pub struct HeadParams {
    pub entries: Vec<ParamEntry>,
    pub params: Arc<GpuBuffer>,
    pub grads: Arc<GpuBuffer>,
    pub stats: Arc<GpuBuffer>,
    pub n_params: usize,
    pub n_stats: usize,
    index: BTreeMap<String, usize>,
}

impl HeadParams {
    /// Uploads the head's tensors from `tensors` (PyTorch names with the
    /// `upsample_net.` prefix), checking every name, shape and value.
    pub fn upload(gpu: &Gpu, tensors: &BTreeMap<String, HostTensor>) -> Result<HeadParams> {
        let mut entries = Vec::new();
        let (mut np, mut ns) = (0, 0);
        for (name, shape, role) in head_tensors() {
            let e = ParamEntry {
                name,
                shape,
                role,
                offset: 0,
            };
            let off = if e.learnable() { &mut np } else { &mut ns };
            let len = e.len();
            entries.push(ParamEntry { offset: *off, ..e });
            *off += len;
        }
        let mut host_p = vec![0f32; np];
        let mut host_s = vec![0f32; ns];
        for e in &entries {
            let t = tensors
                .get(&e.name)
                .ok_or_else(|| Error::tensor(&e.name, "missing from the head's weights"))?;
            if t.shape != e.shape {
                return Err(Error::tensor(&e.name, format!("has shape {:?}, expected {:?}", t.shape, e.shape)));
            }
            if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
                return Err(Error::tensor(&e.name, format!("element {i} is not finite ({})", t.data[i])));
            }
            let dst = if e.learnable() { &mut host_p } else { &mut host_s };
            dst[e.offset..e.offset + e.len()].copy_from_slice(&t.data);
        }
        let up = |data: &[f32]| {
            let b = gpu.buffer(data.len().max(1) as u64 * 4);
            gpu.queue.write_buffer(b.raw(), 0, bytemuck::cast_slice(data));
            b
        };
        let index = entries.iter().enumerate().map(|(i, e)| (e.name.clone(), i)).collect();
        Ok(HeadParams {
            params: up(&host_p),
            grads: up(&vec![0f32; np]),
            stats: up(&host_s),
            entries,
            n_params: np,
            n_stats: ns,
            index,
        })
    }

    pub fn entry(&self, name: &str) -> &ParamEntry {
        let i = *self.index.get(name).unwrap_or_else(|| panic!("the head has no tensor {name}"));
        &self.entries[i]
    }

    /// The tensor `name` in the parameter (learnable) or statistics buffer.
    pub fn slice(&self, name: &str) -> ParamSlice {
        let e = self.entry(name);
        let buf = if e.learnable() { &self.params } else { &self.stats };
        ParamSlice {
            buf: buf.clone(),
            offset: e.offset,
            len: e.len(),
        }
    }

    /// The gradient of learnable tensor `name`.
    pub fn grad(&self, name: &str) -> ParamSlice {
        let e = self.entry(name);
        assert!(e.learnable(), "{name} has no gradient");
        ParamSlice {
            buf: self.grads.clone(),
            offset: e.offset,
            len: e.len(),
        }
    }

    /// All learnable parameters, and all gradients, as one slice each.
    pub fn all_params(&self) -> ParamSlice {
        ParamSlice {
            buf: self.params.clone(),
            offset: 0,
            len: self.n_params,
        }
    }
    pub fn all_grads(&self) -> ParamSlice {
        ParamSlice {
            buf: self.grads.clone(),
            offset: 0,
            len: self.n_params,
        }
    }

    fn bn(&self, prefix: &str) -> BnParams {
        BnParams {
            gamma: self.slice(&format!("{prefix}.weight")),
            beta: self.slice(&format!("{prefix}.bias")),
            running_mean: self.slice(&format!("{prefix}.running_mean")),
            running_var: self.slice(&format!("{prefix}.running_var")),
        }
    }

    /// Downloads every tensor (parameters and running statistics).
    pub fn download(&self, gpu: &Gpu) -> Result<Vec<(String, HostTensor)>> {
        let p = gpu.read_range(&self.params, 0, self.n_params)?;
        let s = gpu.read_range(&self.stats, 0, self.n_stats)?;
        Ok(self
            .entries
            .iter()
            .map(|e| {
                let src = if e.learnable() { &p } else { &s };
                (
                    e.name.clone(),
                    HostTensor::new(e.shape.clone(), src[e.offset..e.offset + e.len()].to_vec()),
                )
            })
            .collect())
    }

    /// Downloads the gradient of every learnable tensor.
    pub fn download_grads(&self, gpu: &Gpu) -> Result<Vec<(String, HostTensor)>> {
        let g = gpu.read_range(&self.grads, 0, self.n_params)?;
        Ok(self
            .entries
            .iter()
            .filter(|e| e.learnable())
            .map(|e| {
                (
                    e.name.clone(),
                    HostTensor::new(e.shape.clone(), g[e.offset..e.offset + e.len()].to_vec()),
                )
            })
            .collect())
    }
}

const P: &str = "upsample_net";

/// One ConvBnReLU (or transposed conv + BN + ReLU) node of the graph, with
/// what its backward pass needs.
struct ConvBn {
    weight: String,
    bn: String,
    geom: ConvGeom,
    x: Fmap,
    pre: Fmap,
    y: Fmap,
    stats: BnStats,
}

/// Where a node's input gradient goes: written, added, or not needed.
enum Dx<'a> {
    Write(&'a Fmap),
    Add(&'a Fmap),
    None,
}

/// The recorded training step of one batch shape.
pub struct TrainGraph {
    pub batch: usize,
    pub h: usize,
    pub w: usize,
    /// Inputs, written before each step: image [B,3,H,W], stage-1 depth
    /// [B,1,H/2,W/2], ground truth and mask [B,1,H,W], range (dmin, R) per item.
    pub image: Fmap,
    pub depth: Fmap,
    pub depth_gt: Fmap,
    pub mask: Fmap,
    pub range: Arc<GpuBuffer>,
    /// Mixture outputs [B,8,H,W] (OUTPUT_CHANNELS, then the mode mask).
    pub out: Fmap,
    /// d loss / d output [B,7,H,W].
    pub dout: Fmap,
    /// [total, depth, smooth, edge, bimodal, count, -, -].
    pub terms: Arc<GpuBuffer>,
    /// Forward, loss and backward.
    pub list: CommandList,
    /// Multiply-accumulates of the forward convolutions.
    pub forward_macs: u64,
    /// Every layer's pre-BatchNorm output and activation, by layer name (for inspection).
    pub activations: Vec<(String, Fmap, Fmap)>,
}

impl TrainGraph {
    /// Records forward, loss and backward for batches of `batch` crops of
    /// `h` x `w` (multiples of 8). Running statistics are updated in the
    /// forward when `update_running` (PyTorch's train mode).
    pub fn record(
        gpu: &Gpu,
        hp: &HeadParams,
        batch: usize,
        h: usize,
        w: usize,
        cfg: &LossConfig,
        update_running: bool,
    ) -> Result<TrainGraph> {
        if !h.is_multiple_of(8) || !w.is_multiple_of(8) || h < 16 || w < 16 || batch == 0 {
            return Err(Error::Invalid(format!(
                "training crops must be multiples of 8 and at least 16x16, got {w}x{h} (batch {batch})"
            )));
        }
        let big = batch as u64 * 32 * (h * w) as u64 * 4;
        if big > 128 << 20 {
            return Err(Error::Invalid(format!(
                "a batch of {batch} crops of {w}x{h} needs {} MiB in one binding (WebGPU's limit is 128 MiB): use smaller crops or batches",
                big >> 20
            )));
        }
        let (h2, w2, h4, w4, h8, w8) = (h / 2, w / 2, h / 4, w / 4, h / 8, w / 8);
        let b = batch;
        let f = |c: usize, hh: usize, ww: usize| Fmap::new(gpu, b, c, hh, ww);
        let image = f(3, h, w);
        let depth = f(1, h2, w2);
        let depth_gt = f(1, h, w);
        let mask = f(1, h, w);
        let range = gpu.buffer((2 * b) as u64 * 4);
        let mut list = CommandList::new();
        let l = &mut list;

        // ---- forward ----
        let dn = f(1, h2, w2);
        record_normalise(gpu, l, &depth, &range, &dn);
        let cat0 = f(16, h, w); // (deconv branch, image branch)
        let cat3 = f(32, h, w); // (f0, u3)
        let cat2 = f(64, h2, w2); // (f1, u2)
        let cat1 = f(128, h4, w4); // (f2, u1)
        let conv = |k: usize, s: usize| ConvKind::Conv {
            k,
            stride: s,
            pad: k / 2,
            dil: 1,
        };
        let node = |l: &mut CommandList, name: &str, bn: &str, cin: usize, cout: usize, kind: ConvKind, x: &Fmap, y: Fmap| -> ConvBn {
            let geom = ConvGeom {
                cin,
                cout,
                kind,
                bias: false,
            };
            let (oh, ow) = geom.out_size(x.h, x.w);
            let pre = Fmap::new(gpu, b, cout, oh, ow);
            let weight = match kind {
                ConvKind::Transposed => format!("{P}.{name}.weight"),
                _ => format!("{P}.{name}.conv.weight"),
            };
            let bn = if bn.is_empty() {
                format!("{P}.{name}.bn")
            } else {
                format!("{P}.{bn}")
            };
            record_conv_forward(gpu, l, FORWARD, &geom, x, &hp.slice(&weight), None, &pre);
            let stats = record_bn_forward_train(gpu, l, FORWARD, &pre, &hp.bn(&bn), update_running, true, &y);
            ConvBn {
                weight,
                bn,
                geom,
                x: x.clone(),
                pre,
                y,
                stats,
            }
        };
        let c0 = node(l, "conv0", "", 3, 8, conv(3, 1), &image, cat0.channels(8..16));
        let c1 = node(l, "conv1", "", 1, 8, conv(3, 1), &dn, f(8, h2, w2));
        let c2 = node(l, "conv2", "", 8, 8, conv(3, 1), &c1.y.clone(), f(8, h2, w2));
        let dc = node(l, "deconv", "bn", 8, 8, ConvKind::Transposed, &c2.y.clone(), cat0.channels(0..8));
        let e0 = node(l, "mlpconv0", "", 16, 16, conv(3, 1), &cat0, cat3.channels(0..16));
        let e1 = node(l, "mlpconv1", "", 16, 32, conv(5, 2), &e0.y.clone(), f(32, h2, w2));
        let e2 = node(l, "mlpconv2", "", 32, 32, conv(3, 1), &e1.y.clone(), cat2.channels(0..32));
        let e3 = node(l, "mlpconv3", "", 32, 64, conv(5, 2), &e2.y.clone(), f(64, h4, w4));
        let e4 = node(l, "mlpconv4", "", 64, 64, conv(3, 1), &e3.y.clone(), cat1.channels(0..64));
        let e5 = node(l, "mlpconv5", "", 64, 128, conv(5, 2), &e4.y.clone(), f(128, h8, w8));
        let e6 = node(l, "mlpconv6", "", 128, 128, conv(3, 1), &e5.y.clone(), f(128, h8, w8));
        let d6 = node(
            l,
            "mlpdeconv6",
            "bn64",
            128,
            64,
            ConvKind::Transposed,
            &e6.y.clone(),
            cat1.channels(64..128),
        );
        let d4 = node(l, "mlpdeconv4", "bn32", 128, 32, ConvKind::Transposed, &cat1, cat2.channels(32..64));
        let d3 = node(l, "mlpdeconv3", "bn16", 64, 16, ConvKind::Transposed, &cat2, cat3.channels(16..32));
        let out_geom = ConvGeom {
            cin: 32,
            cout: 6,
            kind: conv(1, 1),
            bias: true,
        };
        let z = f(6, h, w);
        let (wo, bo) = (format!("{P}.mlpconvOut.weight"), format!("{P}.mlpconvOut.bias"));
        record_conv_forward(gpu, l, FORWARD, &out_geom, &cat3, &hp.slice(&wo), Some(&hp.slice(&bo)), &z);
        let out = f(8, h, w);
        record_mixture_forward(gpu, l, FORWARD, &z, &dn, &range, &out);
        let forward_macs = l.total_macs();

        // ---- loss ----
        let terms = gpu.buffer(8 * 4);
        let dout = f(7, h, w);
        let maps = LossMaps {
            out: &out,
            gt: &depth_gt,
            mask: &mask,
            terms: &terms,
            dout: &dout,
        };
        record_loss(gpu, l, LOSS, cfg, &maps);

        // ---- backward ----
        record_fill(gpu, l, BACKWARD, &hp.grads, 0, hp.n_params, 0.0);
        let dz = f(6, h, w);
        record_mixture_backward(gpu, l, BACKWARD, &z, &out, &range, &dout, &dz);
        record_conv_backward_weight(gpu, l, BACKWARD, &out_geom, &cat3, &dz, &hp.grad(&wo), Some(&hp.grad(&bo)));
        let dcat3 = f(32, h, w);
        record_conv_backward_data(gpu, l, BACKWARD, &out_geom, &dz, &hp.slice(&wo), &dcat3, false);
        let dcat2 = f(64, h2, w2);
        let dcat1 = f(128, h4, w4);
        let dcat0 = f(16, h, w);
        let back = |l: &mut CommandList, n: &ConvBn, dy: &Fmap, dx: Dx| {
            let dpre = Fmap::new(gpu, b, n.pre.c, n.pre.h, n.pre.w);
            let bnp = hp.bn(&n.bn);
            let (dg, db) = (hp.grad(&format!("{}.weight", n.bn)), hp.grad(&format!("{}.bias", n.bn)));
            record_bn_backward(gpu, l, BACKWARD, &n.pre, &n.y, dy, &bnp, &n.stats, true, &dpre, &dg, &db);
            record_conv_backward_weight(gpu, l, BACKWARD, &n.geom, &n.x, &dpre, &hp.grad(&n.weight), None);
            match dx {
                Dx::Write(t) => record_conv_backward_data(gpu, l, BACKWARD, &n.geom, &dpre, &hp.slice(&n.weight), t, false),
                Dx::Add(t) => record_conv_backward_data(gpu, l, BACKWARD, &n.geom, &dpre, &hp.slice(&n.weight), t, true),
                Dx::None => {}
            }
        };
        // decoder, from the top: each writes the whole concatenation below it
        back(l, &d3, &dcat3.channels(16..32), Dx::Write(&dcat2));
        back(l, &d4, &dcat2.channels(32..64), Dx::Write(&dcat1));
        let df3 = f(128, h8, w8);
        back(l, &d6, &dcat1.channels(64..128), Dx::Write(&df3));
        // encoder, from the bottom: skips add their part to the decoder's
        let dt5 = f(128, h8, w8);
        back(l, &e6, &df3, Dx::Write(&dt5));
        back(l, &e5, &dt5, Dx::Add(&dcat1.channels(0..64)));
        let dt3 = f(64, h4, w4);
        back(l, &e4, &dcat1.channels(0..64), Dx::Write(&dt3));
        back(l, &e3, &dt3, Dx::Add(&dcat2.channels(0..32)));
        let dt1 = f(32, h2, w2);
        back(l, &e2, &dcat2.channels(0..32), Dx::Write(&dt1));
        back(l, &e1, &dt1, Dx::Add(&dcat3.channels(0..16)));
        back(l, &e0, &dcat3.channels(0..16), Dx::Write(&dcat0));
        // front end: the inputs (image, depth) need no gradient
        let dc2 = f(8, h2, w2);
        back(l, &dc, &dcat0.channels(0..8), Dx::Write(&dc2));
        let dc1 = f(8, h2, w2);
        back(l, &c2, &dc2, Dx::Write(&dc1));
        back(l, &c1, &dc1, Dx::None);
        back(l, &c0, &dcat0.channels(8..16), Dx::None);
        let activations = [&c0, &c1, &c2, &dc, &e0, &e1, &e2, &e3, &e4, &e5, &e6, &d6, &d4, &d3]
            .iter()
            .map(|n| (n.bn.clone(), n.pre.clone(), n.y.clone()))
            .collect();
        Ok(TrainGraph {
            batch,
            h,
            w,
            image,
            depth,
            depth_gt,
            mask,
            range,
            out,
            dout,
            terms,
            list,
            forward_macs,
            activations,
        })
    }

    /// Writes one batch of inputs (dense [B,...] arrays, `range` = (dmin, R) per item).
    pub fn write_inputs(&self, gpu: &Gpu, image: &[f32], depth: &[f32], depth_gt: &[f32], mask: &[f32], range: &[f32]) -> Result<()> {
        let checks = [
            ("image", image.len(), self.image.len()),
            ("depth", depth.len(), self.depth.len()),
            ("depth_gt", depth_gt.len(), self.depth_gt.len()),
            ("mask", mask.len(), self.mask.len()),
            ("range", range.len(), 2 * self.batch),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(Error::tensor(name, format!("has {got} elements, the training step expects {want}")));
            }
        }
        let w = |t: &Fmap, d: &[f32]| gpu.queue.write_buffer(t.buf.raw(), 0, bytemuck::cast_slice(d));
        w(&self.image, image);
        w(&self.depth, depth);
        w(&self.depth_gt, depth_gt);
        w(&self.mask, mask);
        gpu.queue.write_buffer(self.range.raw(), 0, bytemuck::cast_slice(range));
        Ok(())
    }
}

/// Records `dn = (d - dmin) / R` per batch item (SPEC 4: linear normalisation).
fn record_normalise(gpu: &Gpu, list: &mut CommandList, depth: &Fmap, range: &Arc<GpuBuffer>, dn: &Fmap) {
    let per = depth.c * depth.plane();
    let p = Params::new().u(depth.len()).u(per);
    list.push(
        FORWARD,
        crate::gpu::KernelSpec::new(Shader::DepthNormalise),
        vec![p.upload(gpu), range.into(), depth.binding(), dn.binding()],
        depth.len(),
        0,
    );
}
