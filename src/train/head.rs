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
use crate::model::ddl_head::{CONCATS, HEAD_LAYERS, HeadLayer, InputGrad, LayerInput, LayerOp, LayerOutput, input_grad};
use crate::nn::Shaped;
use crate::nn::batchnorm::{BnBackward, BnForward, BnParams, BnStats, record_bn_backward_pass, record_bn_forward};
use crate::nn::conv_train::{ConvBackwardData, ConvBackwardWeight, ConvForward, ConvGeom};
use crate::nn::fmap::{Fmap, ParamSlice};
use crate::nn::mixture::{MixtureBackward, record_mixture_backward_pass, record_mixture_forward};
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
    /// The entry's elements in its flat buffer.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
    /// The entry's tensor out of the contents of its flat buffer (or of one laid out alike).
    pub fn tensor_in(&self, flat: &[f32]) -> HostTensor {
        HostTensor::new(self.shape.clone(), flat[self.range()].to_vec())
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
        Self::upload_layout(gpu, tensors, head_tensors())
    }

    /// Uploads the tensors `layout` lists (name, shape, role; in that order)
    /// from `tensors`: the head's ([`head_tensors`]) or the whole network's
    /// ([`crate::train::whole::network_tensors`]).
    pub fn upload_layout(
        gpu: &Gpu,
        tensors: &BTreeMap<String, HostTensor>,
        layout: Vec<(String, Vec<usize>, TensorRole)>,
    ) -> Result<HeadParams> {
        let mut entries = Vec::new();
        let (mut np, mut ns) = (0, 0);
        for (name, shape, role) in layout {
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
            dst[e.range()].copy_from_slice(&t.data);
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
        ParamSlice::new(buf.clone(), e.offset, e.len())
    }

    /// The gradient of learnable tensor `name`.
    pub fn grad(&self, name: &str) -> ParamSlice {
        let e = self.entry(name);
        assert!(e.learnable(), "{name} has no gradient");
        ParamSlice::new(self.grads.clone(), e.offset, e.len())
    }

    /// All learnable parameters, and all gradients, as one slice each.
    pub fn all_params(&self) -> ParamSlice {
        ParamSlice::new(self.params.clone(), 0, self.n_params)
    }
    pub fn all_grads(&self) -> ParamSlice {
        ParamSlice::new(self.grads.clone(), 0, self.n_params)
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
            .map(|e| (e.name.clone(), e.tensor_in(if e.learnable() { &p } else { &s })))
            .collect())
    }

    /// Downloads the gradient of every learnable tensor.
    pub fn download_grads(&self, gpu: &Gpu) -> Result<Vec<(String, HostTensor)>> {
        let g = gpu.read_range(&self.grads, 0, self.n_params)?;
        Ok(self
            .entries
            .iter()
            .filter(|e| e.learnable())
            .map(|e| (e.name.clone(), e.tensor_in(&g)))
            .collect())
    }
}

/// One ConvBnReLU (or transposed conv + BN + ReLU) node of the graph, with
/// what its backward pass needs.
struct ConvBn {
    layer: &'static HeadLayer,
    weight: String,
    bn: String,
    geom: ConvGeom,
    x: Fmap,
    pre: Fmap,
    y: Fmap,
    stats: BnStats,
}

/// The output convolution (1x1 with bias) and its input and result.
struct OutConv {
    geom: ConvGeom,
    weight: String,
    bias: String,
    x: Fmap,
    z: Fmap,
}

/// Where a node's input gradient goes: written, added, or not needed.
enum Dx {
    Write(Fmap),
    Add(Fmap),
    None,
}

/// The forward's maps that the loss and the backward read.
struct Forward {
    /// The ConvBn nodes in [`HEAD_LAYERS`] order.
    nodes: Vec<ConvBn>,
    head_out: OutConv,
    /// Mixture outputs [B,8,H,W].
    out: Fmap,
}

/// The graph's inputs, written before each step.
struct Inputs {
    image: Fmap,
    depth: Fmap,
    depth_gt: Fmap,
    mask: Fmap,
    range: Arc<GpuBuffer>,
}

/// What recording needs at hand: the device, the head's tensors and the batch size.
struct Recorder<'a> {
    gpu: &'a Gpu,
    hp: &'a HeadParams,
    batch: usize,
}

/// Errors unless `batch` crops of `w` x `h` fit the training graph.
fn check_crops(batch: usize, h: usize, w: usize) -> Result<()> {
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
    Ok(())
}

impl Recorder<'_> {
    /// A fresh [B, c, h, w] map.
    fn map(&self, c: usize, h: usize, w: usize) -> Fmap {
        Fmap::new(self.gpu, self.batch, c, h, w)
    }

    /// One fresh map per concatenation of [`CONCATS`], for crops of `h` x `w`.
    fn concats(&self, h: usize, w: usize) -> [Fmap; 4] {
        CONCATS.map(|c| self.map(c.channels, h / c.scale, w / c.scale))
    }

    /// Records the forward of a ConvBn `layer` from `x` into `y`.
    fn node(&self, l: &mut CommandList, layer: &'static HeadLayer, x: &Fmap, y: Fmap, update_running: bool) -> ConvBn {
        let (gpu, hp) = (self.gpu, self.hp);
        let geom = layer.geom();
        let (oh, ow) = geom.out_size(x.h, x.w);
        let pre = self.map(layer.cout, oh, ow);
        let weight = layer.weight_name();
        let bn = layer.bn_module().expect("a ConvBn layer has a BatchNorm");
        let w = hp.slice(&weight);
        let conv = ConvForward {
            x,
            weight: &w,
            bias: None,
            y: &pre,
        };
        geom.record_forward(gpu, l, FORWARD, &conv);
        let bnp = hp.bn(&bn);
        let bn_op = BnForward {
            x: &pre,
            params: &bnp,
            update_running,
            relu: true,
            y: &y,
        };
        let stats = record_bn_forward(gpu, l, FORWARD, &bn_op);
        ConvBn {
            layer,
            weight,
            bn,
            geom,
            x: x.clone(),
            pre,
            y,
            stats,
        }
    }

    /// Records the output convolution of `layer` on `x`.
    fn out_conv(&self, l: &mut CommandList, layer: &HeadLayer, x: &Fmap) -> OutConv {
        let geom = layer.geom();
        let (weight, bias) = (layer.weight_name(), layer.bias_name().expect("the output convolution has a bias"));
        let z = self.map(layer.cout, x.h, x.w);
        let (w, b) = (self.hp.slice(&weight), self.hp.slice(&bias));
        let conv = ConvForward {
            x,
            weight: &w,
            bias: Some(&b),
            y: &z,
        };
        geom.record_forward(self.gpu, l, FORWARD, &conv);
        OutConv {
            geom,
            weight,
            bias,
            x: x.clone(),
            z,
        }
    }

    /// Records the forward along [`HEAD_LAYERS`], from the inputs to the mixture outputs.
    fn forward(&self, l: &mut CommandList, inputs: &Inputs, update_running: bool) -> Forward {
        let (h, w) = (inputs.image.h, inputs.image.w);
        let dn = self.map(1, h / 2, w / 2);
        record_normalise(self.gpu, l, &inputs.depth, &inputs.range, &dn);
        let cats = self.concats(h, w);
        let mut nodes: Vec<ConvBn> = Vec::new();
        let mut head_out = None;
        for layer in &HEAD_LAYERS {
            let x = match layer.input {
                LayerInput::Image => inputs.image.clone(),
                LayerInput::DepthNorm => dn.clone(),
                LayerInput::Prev => nodes.last().expect("a layer before").y.clone(),
                LayerInput::Concat(c) => cats[c.0].clone(),
            };
            if layer.op == LayerOp::ConvBias {
                head_out = Some(self.out_conv(l, layer, &x));
                continue;
            }
            let y = match layer.output {
                LayerOutput::Own => {
                    let (oh, ow) = layer.geom().out_size(x.h, x.w);
                    self.map(layer.cout, oh, ow)
                }
                LayerOutput::Concat(c, start) => cats[c.0].channels(start..start + layer.cout),
            };
            nodes.push(self.node(l, layer, &x, y, update_running));
        }
        let head_out = head_out.expect("the head ends in its output convolution");
        let out = self.map(8, h, w);
        record_mixture_forward(self.gpu, l, FORWARD, &head_out.z, &dn, &inputs.range, &out);
        Forward { nodes, head_out, out }
    }

    /// Records the backward of one node from `dy`, its input gradient going as `dx` says.
    fn back(&self, l: &mut CommandList, n: &ConvBn, dy: &Fmap, dx: Dx) {
        let (gpu, hp) = (self.gpu, self.hp);
        let dpre = self.map(n.pre.c, n.pre.h, n.pre.w);
        let bnp = hp.bn(&n.bn);
        let (dg, db) = (hp.grad(&format!("{}.weight", n.bn)), hp.grad(&format!("{}.bias", n.bn)));
        let bn_op = BnBackward {
            x: &n.pre,
            y: &n.y,
            dy,
            params: &bnp,
            stats: &n.stats,
            relu: true,
            dx: &dpre,
            dgamma: &dg,
            dbeta: &db,
        };
        record_bn_backward_pass(gpu, l, BACKWARD, &bn_op);
        let dw = hp.grad(&n.weight);
        let wgrad = ConvBackwardWeight {
            x: &n.x,
            dy: &dpre,
            dw: &dw,
            db: None,
        };
        n.geom.record_backward_weight(gpu, l, BACKWARD, &wgrad);
        let (t, accumulate) = match dx {
            Dx::Write(t) => (t, false),
            Dx::Add(t) => (t, true),
            Dx::None => return,
        };
        let w = hp.slice(&n.weight);
        let op = ConvBackwardData {
            dy: &dpre,
            weight: &w,
            dx: &t,
            accumulate,
        };
        n.geom.record_backward_data(gpu, l, BACKWARD, &op);
    }

    /// Where the gradient of `HEAD_LAYERS[i]`'s input `x` goes; a map of its own is
    /// kept in `pending` for the layer before.
    fn input_grad(&self, i: usize, x: &Fmap, dcats: &[Fmap; 4], pending: &mut Option<Fmap>) -> Dx {
        match input_grad(&HEAD_LAYERS, i) {
            InputGrad::None => Dx::None,
            InputGrad::Write(c) => Dx::Write(dcats[c.0].clone()),
            InputGrad::WriteOwn => {
                let t = self.map(x.c, x.h, x.w);
                *pending = Some(t.clone());
                Dx::Write(t)
            }
            InputGrad::Add(c, start) => Dx::Add(dcats[c.0].channels(start..start + x.c)),
        }
    }

    /// Records the backward from `dout` (d loss / d output) to every learnable tensor,
    /// the table in reverse: each decoder writes the whole concatenation below it, the
    /// encoder's skips add their part to the decoder's, and the inputs need no gradient.
    fn backward(&self, l: &mut CommandList, f: &Forward, range: &Arc<GpuBuffer>, dout: &Fmap) {
        let (gpu, hp, o) = (self.gpu, self.hp, &f.head_out);
        record_fill(gpu, l, BACKWARD, &hp.grads, 0, hp.n_params, 0.0);
        let dz = self.map(o.z.c, o.z.h, o.z.w);
        let mix = MixtureBackward {
            z: &o.z,
            out: &f.out,
            range,
            dout,
            dz: &dz,
        };
        record_mixture_backward_pass(gpu, l, BACKWARD, &mix);
        let (gw, gb) = (hp.grad(&o.weight), hp.grad(&o.bias));
        let wgrad = ConvBackwardWeight {
            x: &o.x,
            dy: &dz,
            dw: &gw,
            db: Some(&gb),
        };
        o.geom.record_backward_weight(gpu, l, BACKWARD, &wgrad);
        let dcats = self.concats(o.x.h, o.x.w);
        let mut pending = None;
        let Dx::Write(dx) = self.input_grad(HEAD_LAYERS.len() - 1, &o.x, &dcats, &mut pending) else {
            unreachable!("the output convolution reads a whole concatenation")
        };
        let w = hp.slice(&o.weight);
        let op = ConvBackwardData {
            dy: &dz,
            weight: &w,
            dx: &dx,
            accumulate: false,
        };
        o.geom.record_backward_data(gpu, l, BACKWARD, &op);
        for (i, n) in f.nodes.iter().enumerate().rev() {
            let dy = match n.layer.output {
                LayerOutput::Concat(c, start) => dcats[c.0].channels(start..start + n.layer.cout),
                LayerOutput::Own => pending.take().expect("the next layer wrote this one's gradient"),
            };
            let dx = self.input_grad(i, &n.x, &dcats, &mut pending);
            self.back(l, n, &dy, dx);
        }
    }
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
        check_crops(batch, h, w)?;
        let r = Recorder { gpu, hp, batch };
        let inputs = Inputs {
            image: r.map(3, h, w),
            depth: r.map(1, h / 2, w / 2),
            depth_gt: r.map(1, h, w),
            mask: r.map(1, h, w),
            range: gpu.buffer((2 * batch) as u64 * 4),
        };
        let mut list = CommandList::new();
        let fwd = r.forward(&mut list, &inputs, update_running);
        let forward_macs = list.total_macs();
        let terms = gpu.buffer(8 * 4);
        let dout = r.map(7, h, w);
        let maps = LossMaps {
            out: &fwd.out,
            gt: &inputs.depth_gt,
            mask: &inputs.mask,
            terms: &terms,
            dout: &dout,
        };
        record_loss(gpu, &mut list, LOSS, cfg, &maps);
        r.backward(&mut list, &fwd, &inputs.range, &dout);
        let activations = fwd.nodes.iter().map(|n| (n.bn.clone(), n.pre.clone(), n.y.clone())).collect();
        let Inputs {
            image,
            depth,
            depth_gt,
            mask,
            range,
        } = inputs;
        Ok(TrainGraph {
            batch,
            h,
            w,
            image,
            depth,
            depth_gt,
            mask,
            range,
            out: fwd.out,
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

/// `struct P` of `shaders/train/depth_normalise.wgsl` (its size is checked against naga's layout
/// of the WGSL struct in `tests/shaders_validate.rs`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NormaliseParams {
    /// Elements of the depth batch.
    pub n: u32,
    /// Elements of one item.
    pub per_item: u32,
}

/// Records `dn = (d - dmin) / R` per batch item (SPEC 4: linear normalisation).
fn record_normalise(gpu: &Gpu, list: &mut CommandList, depth: &Fmap, range: &Arc<GpuBuffer>, dn: &Fmap) {
    let p = NormaliseParams {
        n: u32::try_from(depth.len()).expect("kernel parameter exceeds u32"),
        per_item: u32::try_from(depth.c * depth.plane()).expect("kernel parameter exceeds u32"),
    };
    list.push(
        FORWARD,
        crate::gpu::KernelSpec::new(Shader::DepthNormalise),
        vec![
            (&gpu.uniform(bytemuck::bytes_of(&p))).into(),
            range.into(),
            depth.binding(),
            dn.binding(),
        ],
        depth.len(),
        0,
    );
}
