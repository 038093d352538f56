//! The PatchMatch stages' 1x1x1 MLP blocks in training mode (SPEC 3.2.5,
//! 3.3 d3 and d5; docs/training-full.md): `similarity_net`,
//! `feature_weight_net` and `pixel_wise_net`, each
//! `conv0 (G->16) + BN + ReLU, conv1 (16->8) + BN + ReLU, last (8->1, bias)`,
//! the feature-weight net followed by a sigmoid.
//!
//! A call's input is a batch of `[G, D, H, W]` volumes (D: hypotheses or
//! evaluation neighbours). A 1x1x1 convolution mixes channels only, so the
//! volume is a `[G, D*H, W]` map ([`volume_map`]) and every layer is a 1x1
//! `conv_train` convolution; train-mode BatchNorm3d's statistics run over
//! batch x D x H x W, which is exactly `batchnorm`'s over that map. One
//! [`record_mlp_forward`] is one BatchNorm call of the original (the running
//! statistics updated once per layer when asked). The one new kernel is
//! the sigmoid (`mlp_sigmoid`, forward and backward).
//!
//! [`MlpBlock::layers`] is the one description of a block, read by the GPU
//! forward and backward and by the CPU twin ([`mlp_forward_t`],
//! [`mlp_backward_t`], generic over [`Real`] so that an f64 copy can be
//! checked against central differences). No float atomics: every sum is a
//! fixed-order reduction, so a step gives the same bits each run.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::Shaped;
use crate::nn::batchnorm::{BN_EPS, BnBackward, BnForward, BnParams, BnStats, record_bn_backward_pass, record_bn_forward};
use crate::nn::conv_train::{ConvBackwardData, ConvBackwardWeight, ConvForward, ConvGeom};
use crate::nn::fmap::{Fmap, ParamSlice, uniform, word};
use crate::nn::mixture::Real;

const FORWARD: &str = "mlp_forward";
const BACKWARD: &str = "mlp_backward";
/// Elements a map may hold: `div_rt` (common.wgsl) decodes indices below 2^28.
const MAX_ELEMENTS: usize = 1 << 28;

// ---- the block's description -------------------------------------------------------

/// Which of the three PatchMatch MLPs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MlpKind {
    /// `evaluation.similarity_net`: the cost `s [NH, H, W]` from the aggregated correlation.
    Similarity,
    /// `feature_weight_net`: `sigmoid(MLP)` over the 9 evaluation neighbours.
    FeatureWeight,
    /// `evaluation.pixel_wise_net` (stage 3): the view weight's logits (its
    /// sigmoid and max are `pm_view_weight_bwd`'s).
    PixelWise,
}

/// What follows a layer's convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum After {
    /// BatchNorm3d (train mode) then ReLU; the convolution has no bias.
    BnRelu,
    /// Nothing; the convolution has a bias.
    Bias,
}

/// One layer: a 1x1x1 convolution `cin -> cout` (module `name`) and what follows it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpLayer {
    pub name: &'static str,
    pub cin: usize,
    pub cout: usize,
    pub after: After,
}

impl MlpLayer {
    /// The layer as a 1x1 training convolution.
    pub fn geom(&self) -> ConvGeom {
        ConvGeom::conv(self.cin, self.cout, 1, 1, 0, self.after == After::Bias)
    }

    /// The layer as the shared train-layer helpers see it.
    pub fn train_layer(&self) -> TrainLayer {
        TrainLayer {
            name: self.name,
            geom: self.geom(),
            bn: self.after == After::BnRelu,
        }
    }

    /// The parameter tensors of the layer: (name under the block, length, learnable).
    pub fn tensors(&self) -> Vec<MlpTensor> {
        self.train_layer().tensors()
    }
}

/// A training layer as the shared helpers of this module see it (also
/// FeatureNet's, src/nn/featurenet_train.rs): a convolution `geom` of module
/// `name`, followed by train-mode BatchNorm + ReLU when `bn` (the
/// convolution has no bias then).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrainLayer {
    pub name: &'static str,
    pub geom: ConvGeom,
    pub bn: bool,
}

impl TrainLayer {
    /// The parameter tensors, named as in the state dict under `name`:
    /// `conv.weight` and `bn.{weight, bias, running_mean, running_var}`, or
    /// `weight` (and `bias` when the convolution has one).
    pub fn tensors(&self) -> Vec<MlpTensor> {
        let t = |name: String, len: usize, learnable: bool| MlpTensor { name, len, learnable };
        let (n, co, wl) = (self.name, self.geom.cout, self.geom.weight_len());
        if self.bn {
            return vec![
                t(format!("{n}.conv.weight"), wl, true),
                t(format!("{n}.bn.weight"), co, true),
                t(format!("{n}.bn.bias"), co, true),
                t(format!("{n}.bn.running_mean"), co, false),
                t(format!("{n}.bn.running_var"), co, false),
            ];
        }
        let mut v = vec![t(format!("{n}.weight"), wl, true)];
        if self.geom.bias {
            v.push(t(format!("{n}.bias"), co, true));
        }
        v
    }

    /// The parameters from `get(tensor)` for every tensor of [`TrainLayer::tensors`].
    pub fn params(&self, mut get: impl FnMut(&MlpTensor) -> ParamSlice) -> MlpLayerParams {
        let ts = self.tensors();
        let weight = get(&ts[0]);
        if !self.bn {
            let bias = ts.get(1).map(get);
            return MlpLayerParams { weight, bias, bn: None };
        }
        let [gamma, beta, running_mean, running_var] = [1, 2, 3, 4].map(|i| get(&ts[i]));
        let bn = BnParams {
            gamma,
            beta,
            running_mean,
            running_var,
        };
        MlpLayerParams {
            weight,
            bias: None,
            bn: Some(bn),
        }
    }

    /// The gradients from `get(tensor)` for every learnable tensor of [`TrainLayer::tensors`].
    pub fn grads(&self, mut get: impl FnMut(&MlpTensor) -> ParamSlice) -> MlpLayerGrads {
        let ts = self.tensors();
        let weight = get(&ts[0]);
        if self.bn {
            let gamma_beta = Some((get(&ts[1]), get(&ts[2])));
            return MlpLayerGrads {
                weight,
                bias: None,
                gamma_beta,
            };
        }
        MlpLayerGrads {
            weight,
            bias: ts.get(1).map(get),
            gamma_beta: None,
        }
    }

    /// Errors (naming the tensor) unless `p` holds this layer's tensors.
    pub fn check_params(&self, p: &MlpLayerParams) -> Result<()> {
        let ts = self.tensors();
        let bn = p.bn.as_ref().map(|b| [&b.gamma, &b.beta, &b.running_mean, &b.running_var]);
        let slices: Vec<&ParamSlice> = match (self.bn, p.bias.as_ref(), bn) {
            (true, None, Some(bn)) => std::iter::once(&p.weight).chain(bn).collect(),
            (false, bias, None) if bias.is_some() == self.geom.bias => std::iter::once(&p.weight).chain(bias).collect(),
            _ => return invalid(format!("layer {}: bias / BatchNorm do not match the layer", self.name)),
        };
        ts.iter().zip(slices).try_for_each(|(t, s)| check_slice(&t.name, s, t.len))
    }

    /// Errors (naming the tensor) unless `g` holds this layer's gradients.
    pub fn check_grads(&self, g: &MlpLayerGrads) -> Result<()> {
        let ts: Vec<MlpTensor> = self.tensors().into_iter().filter(|t| t.learnable).collect();
        let slices: Vec<&ParamSlice> = match (self.bn, g.bias.as_ref(), g.gamma_beta.as_ref()) {
            (true, None, Some((dg, db))) => vec![&g.weight, dg, db],
            (false, bias, None) if bias.is_some() == self.geom.bias => std::iter::once(&g.weight).chain(bias).collect(),
            _ => return invalid(format!("layer {}: bias / BatchNorm gradients do not match the layer", self.name)),
        };
        ts.iter()
            .zip(slices)
            .try_for_each(|(t, s)| check_slice(&format!("d {}", t.name), s, t.len))
    }

    /// The host layer from `take(n)`, which hands out the next `n` learnable values.
    pub fn host<T: Real>(&self, mut take: impl FnMut(usize) -> Vec<T>) -> MlpHostLayer<T> {
        let (co, weight) = (self.geom.cout, take(self.geom.weight_len()));
        let mut l = MlpHostLayer {
            weight,
            bias: vec![],
            gamma: vec![],
            beta: vec![],
        };
        if self.bn {
            l.gamma = take(co);
            l.beta = take(co);
        } else if self.geom.bias {
            l.bias = take(co);
        }
        l
    }
}

/// A parameter tensor of a block, named as in the state dict under the block's prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MlpTensor {
    pub name: String,
    pub len: usize,
    pub learnable: bool,
}

/// One MLP block: its kind and its input channels (the correlation groups G).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpBlock {
    pub kind: MlpKind,
    pub groups: usize,
}

impl MlpBlock {
    /// The block's layers, input to output.
    pub fn layers(&self) -> [MlpLayer; 3] {
        let last = match self.kind {
            MlpKind::PixelWise => "conv2",
            _ => "similarity",
        };
        [
            MlpLayer {
                name: "conv0",
                cin: self.groups,
                cout: 16,
                after: After::BnRelu,
            },
            MlpLayer {
                name: "conv1",
                cin: 16,
                cout: 8,
                after: After::BnRelu,
            },
            MlpLayer {
                name: last,
                cin: 8,
                cout: 1,
                after: After::Bias,
            },
        ]
    }

    /// Whether the output is `sigmoid` of the last layer (the feature weights).
    pub fn sigmoid(&self) -> bool {
        self.kind == MlpKind::FeatureWeight
    }

    /// The module's name in the state dict at PatchMatch stage `stage` (1..=3).
    pub fn prefix(&self, stage: usize) -> String {
        match self.kind {
            MlpKind::Similarity => format!("patchmatch_{stage}.evaluation.similarity_net"),
            MlpKind::FeatureWeight => format!("patchmatch_{stage}.feature_weight_net"),
            MlpKind::PixelWise => format!("patchmatch_{stage}.evaluation.pixel_wise_net"),
        }
    }

    /// Every parameter tensor, layer by layer (the packed parameter layout).
    pub fn tensors(&self) -> Vec<MlpTensor> {
        self.layers().iter().flat_map(MlpLayer::tensors).collect()
    }

    /// The learnable tensors (the packed gradient layout, and [`MlpHost`]'s order).
    pub fn learnable(&self) -> Vec<MlpTensor> {
        self.tensors().into_iter().filter(|t| t.learnable).collect()
    }
}

/// The `[b, c, d*h, w]` map of `b` dense `[c, d, h, w]` volumes starting at
/// element `offset` of `buf`.
pub fn volume_map(buf: &Arc<GpuBuffer>, offset: usize, [b, c, d, h, w]: [usize; 5]) -> Fmap {
    Fmap {
        buf: buf.clone(),
        offset,
        bstride: c * d * h * w,
        b,
        c,
        h: d * h,
        w,
    }
}

// ---- parameters on the device ---------------------------------------------------

/// One layer's parameters: the weight `[cout, cin]`, and the bias or the BatchNorm.
pub struct MlpLayerParams {
    pub weight: ParamSlice,
    pub bias: Option<ParamSlice>,
    pub bn: Option<BnParams>,
}

/// A block's parameters on the device, one entry per layer of [`MlpBlock::layers`].
pub struct MlpParams {
    pub layers: Vec<MlpLayerParams>,
}

/// One layer's gradients: weight, and bias or (dgamma, dbeta).
pub struct MlpLayerGrads {
    pub weight: ParamSlice,
    pub bias: Option<ParamSlice>,
    pub gamma_beta: Option<(ParamSlice, ParamSlice)>,
}

/// A block's gradients on the device (overwritten by [`record_mlp_backward`]).
pub struct MlpGrads {
    pub layers: Vec<MlpLayerGrads>,
}

impl MlpParams {
    /// The parameters from `slice(name, len)` for every tensor of [`MlpBlock::tensors`]
    /// (names under the block's prefix, e.g. `conv0.bn.running_var`).
    pub fn new(block: &MlpBlock, mut slice: impl FnMut(&str, usize) -> ParamSlice) -> MlpParams {
        let layers = block
            .layers()
            .into_iter()
            .map(|l| l.train_layer().params(|t| slice(&t.name, t.len)));
        MlpParams { layers: layers.collect() }
    }

    /// The packed layout: [`MlpBlock::tensors`] one after another in `buf` from `offset` on.
    pub fn packed(block: &MlpBlock, buf: &Arc<GpuBuffer>, offset: usize) -> MlpParams {
        MlpParams::new(block, packed_slices(buf, offset))
    }
}

impl MlpGrads {
    /// The gradients from `slice(name, len)` for every tensor of [`MlpBlock::learnable`].
    pub fn new(block: &MlpBlock, mut slice: impl FnMut(&str, usize) -> ParamSlice) -> MlpGrads {
        let layers = block.layers().into_iter().map(|l| l.train_layer().grads(|t| slice(&t.name, t.len)));
        MlpGrads { layers: layers.collect() }
    }

    /// The packed layout: [`MlpBlock::learnable`] one after another in `buf` from `offset` on.
    pub fn packed(block: &MlpBlock, buf: &Arc<GpuBuffer>, offset: usize) -> MlpGrads {
        MlpGrads::new(block, packed_slices(buf, offset))
    }
}

/// Slices of `buf` one after another from `offset` on, in the order they are asked for.
fn packed_slices(buf: &Arc<GpuBuffer>, offset: usize) -> impl FnMut(&str, usize) -> ParamSlice + '_ {
    let mut at = offset;
    move |_, len| {
        at += len;
        ParamSlice::new(buf.clone(), at - len, len)
    }
}

// ---- checks (refusals are errors, not panics) -----------------------------------------

/// A refusal; the message names the tensor, the entry point adds its module
/// ([`in_module`]).
fn invalid<T>(msg: String) -> Result<T> {
    Err(Error::Invalid(msg))
}

/// Puts `module: ` before the message of a refusal (`Error::Invalid`).
pub fn in_module(module: &'static str) -> impl Fn(Error) -> Error {
    move |e| match e {
        Error::Invalid(m) => Error::Invalid(format!("{module}: {m}")),
        e => e,
    }
}

fn check_slice(name: &str, s: &ParamSlice, len: usize) -> Result<()> {
    if s.len != len {
        return invalid(format!("`{name}` has {} elements, the layer needs {len}", s.len));
    }
    if ((s.offset + len) * 4) as u64 > s.buf.size {
        return invalid(format!("`{name}` ends past its buffer"));
    }
    Ok(())
}

/// Errors unless `f` is a `[b, c, h, w]` view inside its buffer.
pub fn check_map(name: &str, f: &Fmap, (b, c, h, w): (usize, usize, usize, usize)) -> Result<()> {
    let got = [f.b, f.c, f.h, f.w];
    if got != [b, c, h, w] {
        return invalid(format!("`{name}` is {got:?}, expected [{b}, {c}, {h}, {w}]"));
    }
    let item = c * h * w;
    if b > 1 && f.bstride < item {
        return invalid(format!("`{name}`: batch stride {} below one item ({item})", f.bstride));
    }
    let end = f.offset + b.saturating_sub(1) * f.bstride + item;
    if end as u64 * 4 > f.buf.size {
        return invalid(format!("`{name}` ends past its buffer"));
    }
    Ok(())
}

/// Errors unless `x` can be the block's input (G channels, more than one
/// value per BatchNorm channel, indices in range).
fn check_input(block: &MlpBlock, x: &Fmap) -> Result<()> {
    if x.c != block.groups {
        return invalid(format!("input has {} channels, the block takes {} groups", x.c, block.groups));
    }
    if x.b * x.plane() < 2 {
        return invalid(format!(
            "train-mode BatchNorm needs more than one value per channel, the input has {}",
            x.b * x.plane()
        ));
    }
    if 16 * x.b * x.plane() >= MAX_ELEMENTS {
        return invalid(format!("{} voxels are over the kernels' index range", x.b * x.plane()));
    }
    check_map("x", x, (x.b, x.c, x.h, x.w))
}

/// Errors unless there is one entry per layer and `check(layer, entry)` passes for each.
pub fn check_layers<P>(what: &str, layers: &[TrainLayer], got: &[P], check: impl Fn(&TrainLayer, &P) -> Result<()>) -> Result<()> {
    if got.len() != layers.len() {
        return invalid(format!("{} layers of {what} for {}", got.len(), layers.len()));
    }
    layers.iter().zip(got).try_for_each(|(l, p)| check(l, p))
}

impl MlpBlock {
    fn train_layers(&self) -> Vec<TrainLayer> {
        self.layers().iter().map(MlpLayer::train_layer).collect()
    }
}

impl MlpParams {
    fn check(&self, block: &MlpBlock) -> Result<()> {
        check_layers("parameters", &block.train_layers(), &self.layers, TrainLayer::check_params)
    }
}

impl MlpGrads {
    fn check(&self, block: &MlpBlock) -> Result<()> {
        check_layers("gradients", &block.train_layers(), &self.layers, TrainLayer::check_grads)
    }
}

// ---- the sigmoid kernel ----------------------------------------------------------

/// `struct P` of mlp_sigmoid.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MlpSigmoidParams {
    pub n: u32,
    pub b: u32,
    pub backward: u32,
    pub pad0: u32,
    pub src_off: u32,
    pub src_bstride: u32,
    pub y_off: u32,
    pub y_bstride: u32,
    pub dst_off: u32,
    pub dst_bstride: u32,
    pub pad1: [u32; 2],
}

/// Records `dst = sigmoid(src)` (no `y`), or `dst = src * y (1 - y)` with the
/// forward's output `y`; one-channel maps of one shape.
fn record_sigmoid(gpu: &Gpu, list: &mut CommandList, label: &'static str, src: &Fmap, y: Option<&Fmap>, dst: &Fmap) {
    let yv = y.unwrap_or(src);
    let p = MlpSigmoidParams {
        n: word(src.plane()),
        b: word(src.b),
        backward: y.is_some() as u32,
        src_off: word(src.offset),
        src_bstride: word(src.bstride),
        y_off: word(yv.offset),
        y_bstride: word(yv.bstride),
        dst_off: word(dst.offset),
        dst_bstride: word(dst.bstride),
        ..bytemuck::Zeroable::zeroed()
    };
    let bindings = vec![uniform(gpu, &p), src.binding(), yv.binding(), dst.binding()];
    list.push(label, KernelSpec::new(Shader::MlpSigmoid), bindings, src.b * src.plane(), 0);
}

// ---- the GPU forward and backward -----------------------------------------------------

/// A forward call: the block, its input `x` `[B, G, D*H, W]` ([`volume_map`]),
/// its parameters; the running statistics updated when `update_running`.
pub struct MlpForward<'a> {
    pub block: MlpBlock,
    pub x: &'a Fmap,
    pub params: &'a MlpParams,
    pub update_running: bool,
}

/// One ConvBnReLU layer's saved tensors.
pub struct MlpNode {
    /// The convolution's input, its output (BatchNorm's input) and the layer's output.
    pub x: Fmap,
    pub pre: Fmap,
    pub y: Fmap,
    pub stats: BnStats,
}

/// What the backward needs of a forward; `out` `[B, 1, D*H, W]` is the block's
/// output (the feature weights, else the last layer's `z`). The input `x`
/// must not change before the backward.
pub struct MlpTape {
    pub block: MlpBlock,
    pub nodes: Vec<MlpNode>,
    pub z: Fmap,
    pub out: Fmap,
}

/// Records one ConvBnReLU layer (`geom` without bias, `p` with its BatchNorm,
/// checked by the caller) on `x` into fresh maps: the convolution, then
/// train-mode BatchNorm + ReLU (the running statistics updated when asked).
pub fn record_conv_bn(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    (geom, p): (&ConvGeom, &MlpLayerParams),
    x: &Fmap,
    update_running: bool,
) -> MlpNode {
    let (oh, ow) = geom.out_size(x.h, x.w);
    let (pre, y) = (Fmap::new(gpu, x.b, geom.cout, oh, ow), Fmap::new(gpu, x.b, geom.cout, oh, ow));
    let conv = ConvForward {
        x,
        weight: &p.weight,
        bias: None,
        y: &pre,
    };
    geom.record_forward(gpu, list, label, &conv);
    let bn = BnForward {
        x: &pre,
        params: p.bn.as_ref().expect("checked: a BatchNorm layer"),
        update_running,
        relu: true,
        y: &y,
    };
    let stats = record_bn_forward(gpu, list, label, &bn);
    MlpNode {
        x: x.clone(),
        pre,
        y,
        stats,
    }
}

/// Records a convolution without BatchNorm (`geom`, `p` with its bias when it
/// has one; checked by the caller) on `x` into a fresh map.
pub fn record_conv_plain(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    (geom, p): (&ConvGeom, &MlpLayerParams),
    x: &Fmap,
) -> Fmap {
    let (oh, ow) = geom.out_size(x.h, x.w);
    let y = Fmap::new(gpu, x.b, geom.cout, oh, ow);
    let conv = ConvForward {
        x,
        weight: &p.weight,
        bias: p.bias.as_ref(),
        y: &y,
    };
    geom.record_forward(gpu, list, label, &conv);
    y
}

/// The backward of [`record_conv_plain`] from `dy`, the forward's input `x`:
/// the weight (and bias) gradients overwritten, `dx` written.
pub fn back_conv_plain(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    (geom, p, g): (&ConvGeom, &MlpLayerParams, &MlpLayerGrads),
    (x, dy): (&Fmap, &Fmap),
    dx: &Fmap,
) {
    let wgrad = ConvBackwardWeight {
        x,
        dy,
        dw: &g.weight,
        db: g.bias.as_ref(),
    };
    geom.record_backward_weight(gpu, list, label, &wgrad);
    let data = ConvBackwardData {
        dy,
        weight: &p.weight,
        dx,
        accumulate: false,
    };
    geom.record_backward_data(gpu, list, label, &data);
}

/// Records the forward: two ConvBnReLU layers, the last convolution and, for
/// the feature weights, the sigmoid.
pub fn record_mlp_forward(gpu: &Gpu, list: &mut CommandList, a: &MlpForward) -> Result<MlpTape> {
    let (block, x) = (a.block, a.x);
    check_input(&block, x)
        .and_then(|_| a.params.check(&block))
        .map_err(in_module("mlp_train"))?;
    let map = |c: usize| Fmap::new(gpu, x.b, c, x.h, x.w);
    let layers = block.layers();
    let mut nodes: Vec<MlpNode> = Vec::new();
    for (l, p) in layers.iter().zip(&a.params.layers).take(2) {
        let input = nodes.last().map_or(x, |n| &n.y).clone();
        nodes.push(record_conv_bn(gpu, list, FORWARD, (&l.geom(), p), &input, a.update_running));
    }
    let z = record_conv_plain(gpu, list, FORWARD, (&layers[2].geom(), &a.params.layers[2]), &nodes[1].y);
    let out = if block.sigmoid() {
        let s = map(1);
        record_sigmoid(gpu, list, FORWARD, &z, None, &s);
        s
    } else {
        z.clone()
    };
    Ok(MlpTape { block, nodes, z, out })
}

/// A backward call: from `dout = dL/d out` to the gradients (overwritten) and,
/// when `dx` is given, `dL/dx` (written, or added when `accumulate`).
/// `params` must be the forward's.
pub struct MlpBackward<'a> {
    pub tape: &'a MlpTape,
    pub dout: &'a Fmap,
    pub params: &'a MlpParams,
    pub grads: &'a MlpGrads,
    pub dx: Option<&'a Fmap>,
    pub accumulate: bool,
}

fn check_backward(a: &MlpBackward) -> Result<()> {
    let (block, out) = (&a.tape.block, &a.tape.out);
    a.params.check(block)?;
    a.grads.check(block)?;
    check_map("dout", a.dout, (out.b, 1, out.h, out.w))?;
    if let Some(dx) = a.dx {
        check_map("dx", dx, (out.b, block.groups, out.h, out.w))?;
        if dx.buf.id == a.dout.buf.id {
            return invalid("dx and dout share a buffer".into());
        }
    }
    Ok(())
}

/// Records the backward, layers in reverse: the sigmoid's, the last
/// convolution's (weight, bias, data), then per ConvBnReLU layer BatchNorm's
/// (through the ReLU), the convolution's weight and data.
pub fn record_mlp_backward(gpu: &Gpu, list: &mut CommandList, a: &MlpBackward) -> Result<()> {
    check_backward(a).map_err(in_module("mlp_train"))?;
    let (tape, out) = (a.tape, &a.tape.out);
    let map = |c: usize| Fmap::new(gpu, out.b, c, out.h, out.w);
    let layers = tape.block.layers();
    let dz = if tape.block.sigmoid() {
        let t = map(1);
        record_sigmoid(gpu, list, BACKWARD, a.dout, Some(out), &t);
        t
    } else {
        a.dout.clone()
    };
    let mut dy = map(8);
    let last = (&layers[2].geom(), &a.params.layers[2], &a.grads.layers[2]);
    back_conv_plain(gpu, list, BACKWARD, last, (&tape.nodes[1].y, &dz), &dy);
    for i in (0..2).rev() {
        let target = if i == 0 { a.dx.cloned() } else { Some(map(layers[i].cin)) };
        let accumulate = i == 0 && a.accumulate;
        back_conv_bn(
            gpu,
            list,
            BACKWARD,
            (&layers[i].geom(), &tape.nodes[i]),
            (&a.params.layers[i], &a.grads.layers[i]),
            &dy,
            (target.as_ref(), accumulate),
        );
        match target {
            Some(t) => dy = t,
            None => break,
        }
    }
    Ok(())
}

/// The backward of one ConvBnReLU layer from `dy` (d layer output): BatchNorm
/// through the ReLU, the weight gradient, and the input gradient into `dx`
/// when given (added when the flag says so); the gradients are overwritten.
pub fn back_conv_bn(
    gpu: &Gpu,
    list: &mut CommandList,
    label: &'static str,
    (geom, n): (&ConvGeom, &MlpNode),
    (p, g): (&MlpLayerParams, &MlpLayerGrads),
    dy: &Fmap,
    (dx, accumulate): (Option<&Fmap>, bool),
) {
    let dpre = Fmap::new(gpu, n.pre.b, n.pre.c, n.pre.h, n.pre.w);
    let (dgamma, dbeta) = g.gamma_beta.as_ref().expect("checked: a BatchNorm layer");
    let bn = BnBackward {
        x: &n.pre,
        y: &n.y,
        dy,
        params: p.bn.as_ref().expect("checked: a BatchNorm layer"),
        stats: &n.stats,
        relu: true,
        dx: &dpre,
        dgamma,
        dbeta,
    };
    record_bn_backward_pass(gpu, list, label, &bn);
    let wgrad = ConvBackwardWeight {
        x: &n.x,
        dy: &dpre,
        dw: &g.weight,
        db: None,
    };
    geom.record_backward_weight(gpu, list, label, &wgrad);
    if let Some(dx) = dx {
        let data = ConvBackwardData {
            dy: &dpre,
            weight: &p.weight,
            dx,
            accumulate,
        };
        geom.record_backward_data(gpu, list, label, &data);
    }
}

// ---- CPU twin (dense [B, C, P] volumes, P = D*H*W voxels per item) ------------------------

/// A block's learnable parameters (or their gradients) on the host, one entry
/// per layer: `weight [cout, cin]`, and `bias` or `gamma`/`beta` (the others empty).
#[derive(Clone, Debug, PartialEq)]
pub struct MlpHostLayer<T> {
    pub weight: Vec<T>,
    pub bias: Vec<T>,
    pub gamma: Vec<T>,
    pub beta: Vec<T>,
}

/// All layers of a block on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpHost<T> {
    pub layers: Vec<MlpHostLayer<T>>,
}

impl<T: Real> MlpHost<T> {
    /// From the packed learnable layout ([`MlpBlock::learnable`]'s order).
    pub fn from_flat(block: &MlpBlock, flat: &[T]) -> MlpHost<T> {
        let mut at = 0;
        let mut take = |n: usize| {
            at += n;
            flat[at - n..at].to_vec()
        };
        let layers = block.layers().into_iter().map(|l| l.train_layer().host(&mut take));
        MlpHost { layers: layers.collect() }
    }

    /// The packed learnable layout (the inverse of [`MlpHost::from_flat`]).
    pub fn flat(&self) -> Vec<T> {
        let parts = self.layers.iter().flat_map(|l| [&l.weight, &l.bias, &l.gamma, &l.beta]);
        parts.flat_map(|v| v.iter().copied()).collect()
    }
}

/// One ConvBnReLU layer of the twin: input, pre-activation, output, batch
/// mean, biased variance, invstd.
#[derive(Clone, Debug)]
pub struct MlpHostNode<T> {
    pub x: Vec<T>,
    pub pre: Vec<T>,
    pub y: Vec<T>,
    pub mean: Vec<T>,
    pub var: Vec<T>,
    pub invstd: Vec<T>,
}

/// The twin's forward: nodes, the last layer's `z` and the output `[B, 1, P]`.
#[derive(Clone, Debug)]
pub struct MlpHostTape<T> {
    pub b: usize,
    pub p: usize,
    pub nodes: Vec<MlpHostNode<T>>,
    pub z: Vec<T>,
    pub out: Vec<T>,
}

/// `y [b, cout, p] = w · x (+ bias)`, input channels summed in index order.
fn conv1x1_t<T: Real>(l: &MlpLayer, x: &[T], w: &[T], bias: &[T], (b, p): (usize, usize)) -> Vec<T> {
    let mut y = vec![T::of(0.0); b * l.cout * p];
    for bi in 0..b {
        for o in 0..l.cout {
            for q in 0..p {
                let mut acc = T::of(0.0);
                for i in 0..l.cin {
                    acc += w[o * l.cin + i] * x[(bi * l.cin + i) * p + q];
                }
                y[(bi * l.cout + o) * p + q] = if bias.is_empty() { acc } else { acc + bias[o] };
            }
        }
    }
    y
}

/// The elements of channel `ch` of a `[b, c, p]` array, item by item.
fn channel(b: usize, c: usize, p: usize, ch: usize) -> impl Iterator<Item = usize> {
    (0..b).flat_map(move |i| (i * c + ch) * p..(i * c + ch + 1) * p)
}

/// Train-mode BatchNorm + ReLU of `pre [b, c, p]`: (y, mean, biased var, invstd),
/// with the kernel's transform `y = x α + (β - mean α)`, `α = invstd γ`.
pub fn bn_relu_t<T: Real>(pre: &[T], gamma: &[T], beta: &[T], (b, c, p): (usize, usize, usize)) -> [Vec<T>; 4] {
    let n = T::of((b * p) as f32);
    let mut y = vec![T::of(0.0); pre.len()];
    let (mut means, mut vars, mut invstds) = (vec![], vec![], vec![]);
    for ch in 0..c {
        // Summed in f64 and rounded once: a sequential f32 sum over the
        // 1e5 elements of a PatchMatch volume drifts by ~1e-4 relative.
        let mut sum = 0f64;
        channel(b, c, p, ch).for_each(|k| sum += pre[k].to_f64());
        let mean = T::of_f64(sum / n.to_f64());
        let mut var_sum = 0f64;
        channel(b, c, p, ch).for_each(|k| var_sum += ((pre[k] - mean) * (pre[k] - mean)).to_f64());
        let var = T::of_f64(var_sum / n.to_f64());
        let invstd = T::of(1.0) / (var + T::of(BN_EPS)).sqrt();
        let alpha = invstd * gamma[ch];
        let shift = beta[ch] - mean * alpha;
        for k in channel(b, c, p, ch) {
            let v = pre[k] * alpha + shift;
            y[k] = if v > T::of(0.0) { v } else { T::of(0.0) };
        }
        means.push(mean);
        vars.push(var);
        invstds.push(invstd);
    }
    [y, means, vars, invstds]
}

fn sigmoid_t<T: Real>(x: T) -> T {
    T::of(1.0) / (T::of(1.0) + (-x).exp())
}

/// CPU twin of [`record_mlp_forward`] on `x [b, G, p]` (`p` voxels per item).
pub fn mlp_forward_t<T: Real>(block: &MlpBlock, prm: &MlpHost<T>, x: &[T], b: usize, p: usize) -> MlpHostTape<T> {
    assert_eq!(x.len(), b * block.groups * p, "mlp cpu: x is not [b, G, p]");
    let layers = block.layers();
    let mut nodes: Vec<MlpHostNode<T>> = Vec::new();
    for (l, w) in layers.iter().zip(&prm.layers).take(2) {
        let input = nodes.last().map_or(x, |n| &n.y).to_vec();
        let pre = conv1x1_t(l, &input, &w.weight, &[], (b, p));
        let [y, mean, var, invstd] = bn_relu_t(&pre, &w.gamma, &w.beta, (b, l.cout, p));
        nodes.push(MlpHostNode {
            x: input,
            pre,
            y,
            mean,
            var,
            invstd,
        });
    }
    let last = &prm.layers[2];
    let z = conv1x1_t(&layers[2], &nodes[1].y, &last.weight, &last.bias, (b, p));
    let out = if block.sigmoid() {
        z.iter().map(|&v| sigmoid_t(v)).collect()
    } else {
        z.clone()
    };
    MlpHostTape { b, p, nodes, z, out }
}

/// d input and (d weight, d bias) of a 1x1 layer from `dy [b, cout, p]`.
fn conv1x1_bwd_t<T: Real>(l: &MlpLayer, x: &[T], w: &[T], dy: &[T], (b, p): (usize, usize)) -> [Vec<T>; 3] {
    let (mut dx, mut dw, mut db) = (vec![T::of(0.0); b * l.cin * p], vec![T::of(0.0); w.len()], vec![T::of(0.0); l.cout]);
    for bi in 0..b {
        for o in 0..l.cout {
            for q in 0..p {
                let g = dy[(bi * l.cout + o) * p + q];
                db[o] += g;
                for i in 0..l.cin {
                    let xi = (bi * l.cin + i) * p + q;
                    dw[o * l.cin + i] += g * x[xi];
                    dx[xi] += g * w[o * l.cin + i];
                }
            }
        }
    }
    [dx, dw, db]
}

/// BatchNorm + ReLU backward (batchnorm.rs's formulas): (d pre, dγ, dβ).
pub fn bn_relu_bwd_t<T: Real>(n: &MlpHostNode<T>, gamma: &[T], dy: &[T], (b, c, p): (usize, usize, usize)) -> [Vec<T>; 3] {
    let nf = T::of((b * p) as f32);
    let g = |k: usize| if n.y[k] > T::of(0.0) { dy[k] } else { T::of(0.0) };
    let mut dx = vec![T::of(0.0); dy.len()];
    let (mut dgamma, mut dbeta) = (vec![], vec![]);
    for (ch, &gm) in gamma.iter().enumerate().take(c) {
        let (mean, invstd) = (n.mean[ch], n.invstd[ch]);
        // summed in f64 and rounded once, as the forward's statistics
        let (mut s64, mut d64) = (0f64, 0f64);
        for k in channel(b, c, p, ch) {
            s64 += g(k).to_f64();
            d64 += ((n.pre[k] - mean) * g(k)).to_f64();
        }
        let (sum, dotp) = (T::of_f64(s64), T::of_f64(d64));
        let k_x = dotp * invstd * invstd / nf;
        for k in channel(b, c, p, ch) {
            dx[k] = (g(k) - sum / nf - (n.pre[k] - mean) * k_x) * invstd * gm;
        }
        dgamma.push(dotp * invstd);
        dbeta.push(sum);
    }
    [dx, dgamma, dbeta]
}

/// CPU twin of [`record_mlp_backward`]: (dL/dx `[b, G, p]`, the gradients).
pub fn mlp_backward_t<T: Real>(block: &MlpBlock, prm: &MlpHost<T>, tape: &MlpHostTape<T>, dout: &[T]) -> (Vec<T>, MlpHost<T>) {
    let (b, p) = (tape.b, tape.p);
    assert_eq!(dout.len(), b * p, "mlp cpu: dout is not [b, 1, p]");
    let layers = block.layers();
    let mut dy: Vec<T> = if block.sigmoid() {
        dout.iter().zip(&tape.out).map(|(&g, &s)| g * s * (T::of(1.0) - s)).collect()
    } else {
        dout.to_vec()
    };
    let mut grads = vec![];
    let [d, dw, db] = conv1x1_bwd_t(&layers[2], &tape.nodes[1].y, &prm.layers[2].weight, &dy, (b, p));
    grads.push(MlpHostLayer {
        weight: dw,
        bias: db,
        gamma: vec![],
        beta: vec![],
    });
    dy = d;
    for i in (0..2).rev() {
        let (l, n) = (&layers[i], &tape.nodes[i]);
        let [dpre, dgamma, dbeta] = bn_relu_bwd_t(n, &prm.layers[i].gamma, &dy, (b, l.cout, p));
        let [d, dw, _] = conv1x1_bwd_t(l, &n.x, &prm.layers[i].weight, &dpre, (b, p));
        grads.push(MlpHostLayer {
            weight: dw,
            bias: vec![],
            gamma: dgamma,
            beta: dbeta,
        });
        dy = d;
    }
    grads.reverse();
    (dy, MlpHost { layers: grads })
}
