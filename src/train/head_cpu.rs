//! A CPU twin of the whole DDL-head training step of [`crate::train::head`]:
//! the same graph (front end, U-Net, mixture activations, loss, backward to
//! every parameter, BatchNorm in train mode with statistics over the whole
//! batch) composed of the layers' CPU twins, in the GPU graph's order and
//! with its concatenation channel order:
//!
//! ```text
//! cat0 = (deconv branch, image branch)   cat3 = (f0, u3)   cat2 = (f1, u2)   cat1 = (f2, u1)
//! ```
//!
//! Everything is a dense `[B, C, H, W]` array ([`Dense`]). The forward is
//! generic over the precision so that [`loss_f64`] (the same graph in f64)
//! can check the f32 gradients of [`train_step_cpu`] by finite differences.
//! Meant for tests: plain loops, one to two seconds per step at 2 x 32 x 48.

use std::collections::BTreeMap;
use std::ops::Range;

use crate::model::ddl_head::{HEAD_LAYERS, HeadLayer, InputGrad, LayerInput, LayerOp, LayerOutput, evaluate, input_grad};
use crate::nn::Shaped;
use crate::nn::batchnorm::{BN_EPS, BN_MOMENTUM, bn_backward_cpu_map, bn_forward_cpu, bn_running_update_cpu};
use crate::nn::conv_train::{ConvGeom, conv_backward_data_cpu, conv_backward_weight_cpu, conv_forward_cpu, conv_forward_f64};
use crate::nn::fmap::HostMap;
use crate::nn::mixture::{Real, ch, mixture_backward_cpu, mixture_forward_t};
use crate::tensor::HostTensor;
use crate::train::init::head_tensors;
use crate::train::loss::{LossConfig, LossTerms, loss_cpu, loss_cpu_t};
use crate::train::step::StepInputs;

/// A dense `[B, C, H, W]` map.
#[derive(Clone, Debug, PartialEq)]
pub struct Dense<T> {
    pub b: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<T>,
}

impl Dense<f32> {
    /// The map as the CPU twins of src/nn read it.
    fn host(&self) -> HostMap<'_> {
        HostMap {
            data: &self.data,
            b: self.b,
            c: self.c,
            h: self.h,
            w: self.w,
        }
    }
}

impl<T: Copy + std::ops::Add<Output = T>> Dense<T> {
    /// Wraps `data`, which must hold `b * c * h * w` values.
    pub fn new(b: usize, c: usize, h: usize, w: usize, data: Vec<T>) -> Dense<T> {
        assert_eq!(data.len(), b * c * h * w, "Dense: {} values for [{b}, {c}, {h}, {w}]", data.len());
        Dense { b, c, h, w, data }
    }

    /// Elements of one plane.
    pub fn plane(&self) -> usize {
        self.h * self.w
    }

    /// The values of item `bi`, channels `range` (contiguous).
    fn item_channels(&self, bi: usize, range: Range<usize>) -> &[T] {
        let p = self.plane();
        &self.data[(bi * self.c + range.start) * p..(bi * self.c + range.end) * p]
    }

    /// A copy of channels `range`.
    pub fn channels(&self, range: Range<usize>) -> Dense<T> {
        assert!(range.end <= self.c, "Dense: channels {range:?} of a {}-channel map", self.c);
        let data = (0..self.b)
            .flat_map(|bi| self.item_channels(bi, range.clone()).iter().copied())
            .collect();
        Dense::new(self.b, range.len(), self.h, self.w, data)
    }

    /// The channel concatenation of `parts` (same batch and plane).
    pub fn concat(parts: &[&Dense<T>]) -> Dense<T> {
        let first = parts[0];
        assert!(
            parts.iter().all(|p| (p.b, p.h, p.w) == (first.b, first.h, first.w)),
            "Dense::concat: parts differ in batch or plane size"
        );
        let c = parts.iter().map(|p| p.c).sum();
        let data = (0..first.b)
            .flat_map(|bi| parts.iter().flat_map(move |p| p.item_channels(bi, 0..p.c).iter().copied()))
            .collect();
        Dense::new(first.b, c, first.h, first.w, data)
    }

    /// Adds `other` into channels `start..start + other.c` (element by element, as the GPU's accumulate).
    pub fn add_channels(&mut self, start: usize, other: &Dense<T>) {
        assert!(
            (other.b, other.h, other.w) == (self.b, self.h, self.w) && start + other.c <= self.c,
            "Dense::add_channels: a [{}, {}, {}, {}] map does not fit channels {start}.. of [{}, {}, {}, {}]",
            other.b,
            other.c,
            other.h,
            other.w,
            self.b,
            self.c,
            self.h,
            self.w
        );
        let p = self.plane();
        for bi in 0..self.b {
            let dst = &mut self.data[(bi * self.c + start) * p..(bi * self.c + start + other.c) * p];
            for (d, s) in dst.iter_mut().zip(other.item_channels(bi, 0..other.c)) {
                *d = *d + *s;
            }
        }
    }
}

/// The precisions the forward runs in: f32 (the twins of the GPU kernels)
/// and f64 (finite differences).
trait Twin: Real {
    fn conv(g: &ConvGeom, x: &Dense<Self>, weight: &[Self], bias: Option<&[Self]>) -> Vec<Self>;
    /// Train-mode BatchNorm + ReLU: (y, batch mean, biased batch variance).
    fn bn_relu(x: &Dense<Self>, gamma: &[Self], beta: &[Self]) -> (Vec<Self>, Vec<Self>, Vec<Self>);
}

impl Twin for f32 {
    fn conv(g: &ConvGeom, x: &Dense<f32>, weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        conv_forward_cpu(g, &x.data, x.b, x.h, x.w, weight, bias)
    }
    fn bn_relu(x: &Dense<f32>, gamma: &[f32], beta: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        bn_forward_cpu(x.host(), gamma, beta, true)
    }
}

impl Twin for f64 {
    fn conv(g: &ConvGeom, x: &Dense<f64>, weight: &[f64], bias: Option<&[f64]>) -> Vec<f64> {
        conv_forward_f64(g, &x.data, x.b, x.h, x.w, weight, bias)
    }
    fn bn_relu(x: &Dense<f64>, gamma: &[f64], beta: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (hw, n) = (x.plane(), (x.b * x.plane()) as f64);
        let mut y = vec![0f64; x.data.len()];
        let (mut means, mut vars) = (vec![0f64; x.c], vec![0f64; x.c]);
        for c in 0..x.c {
            let idx = || (0..x.b).flat_map(move |bi| (bi * x.c + c) * hw..(bi * x.c + c + 1) * hw);
            let mean = idx().map(|k| x.data[k]).sum::<f64>() / n;
            let var = idx().map(|k| (x.data[k] - mean).powi(2)).sum::<f64>() / n;
            let invstd = 1.0 / (var + BN_EPS as f64).sqrt();
            for k in idx() {
                y[k] = ((x.data[k] - mean) * invstd * gamma[c] + beta[c]).max(0.0);
            }
            (means[c], vars[c]) = (mean, var);
        }
        (y, means, vars)
    }
}

/// One ConvBnReLU (or transposed conv + BN + ReLU) node, with what its
/// backward pass needs.
struct Node<T> {
    /// The BatchNorm's name (`upsample_net.conv0.bn`, `upsample_net.bn64`, ...).
    bn: String,
    weight: String,
    geom: ConvGeom,
    x: Dense<T>,
    pre: Dense<T>,
    y: Dense<T>,
    mean: Vec<T>,
    var: Vec<T>,
}

/// The head's tensors in the forward's precision.
struct Weights<'a>(&'a BTreeMap<String, HostTensor>);

impl Weights<'_> {
    fn get<T: Real>(&self, name: &str) -> Vec<T> {
        let t = self
            .0
            .get(name)
            .unwrap_or_else(|| panic!("train_step_cpu: the head has no tensor {name}"));
        t.data.iter().map(|&v| T::of(v)).collect()
    }
}

/// The forward of the ConvBn `layer` on `x`.
fn node<T: Twin>(wt: &Weights, layer: &HeadLayer, x: &Dense<T>) -> Node<T> {
    let geom = layer.geom();
    let (oh, ow) = geom.out_size(x.h, x.w);
    let weight = layer.weight_name();
    let bn = layer.bn_module().expect("a ConvBn layer has a BatchNorm");
    let cout = layer.cout;
    let pre = Dense::new(x.b, cout, oh, ow, T::conv(&geom, x, &wt.get(&weight), None));
    let (y, mean, var) = T::bn_relu(&pre, &wt.get(&format!("{bn}.weight")), &wt.get(&format!("{bn}.bias")));
    let y = Dense::new(x.b, cout, oh, ow, y);
    Node {
        bn,
        weight,
        geom,
        x: x.clone(),
        pre,
        y,
        mean,
        var,
    }
}

/// The output convolution (1x1 with bias): the last of [`HEAD_LAYERS`].
fn out_layer() -> &'static HeadLayer {
    let l = HEAD_LAYERS.last().expect("the head has layers");
    assert_eq!(l.op, LayerOp::ConvBias, "the head ends in its output convolution");
    l
}

/// The forward pass up to the mixture outputs.
struct Forward<T> {
    /// The ConvBn nodes in forward order.
    nodes: Vec<Node<T>>,
    /// The input of the output convolution, (f0, u3).
    cat3: Dense<T>,
    /// The output convolution's result [B, 6, H, W].
    z: Dense<T>,
    /// The mixture outputs [B, 8, H, W].
    out: Vec<T>,
}

/// The inputs in the forward's precision.
fn inputs_as<T: Real>(i: &StepInputs) -> (Dense<T>, Dense<T>, Vec<T>) {
    let cv = |v: &[f32]| v.iter().map(|&x| T::of(x)).collect::<Vec<T>>();
    let (b, h, w) = (i.batch, i.h, i.w);
    let image = Dense::new(b, 3, h, w, cv(&i.image));
    let range = cv(&i.range);
    // SPEC 4: Dn = (D1 - dmin) / R per item, as `depth_normalise`
    let per = (h / 2) * (w / 2);
    let dn = i
        .depth
        .iter()
        .enumerate()
        .map(|(k, &d)| (T::of(d) - range[2 * (k / per)]) / range[2 * (k / per) + 1])
        .collect();
    (image, Dense::new(b, 1, h / 2, w / 2, dn), range)
}

/// The graph of `TrainGraph::record`, forward: [`HEAD_LAYERS`] along their wiring.
fn forward<T: Twin>(wt: &Weights, inputs: &StepInputs) -> Forward<T> {
    let (image, dn, range) = inputs_as::<T>(inputs);
    let mut nodes = Vec::new();
    let mut cat3 = None;
    let outer = |input: LayerInput| match input {
        LayerInput::Image => image.clone(),
        LayerInput::DepthNorm => dn.clone(),
        other => panic!("the head's first layer reads {other:?}"),
    };
    let apply = |_: usize, layer: &HeadLayer, x: &Dense<T>| -> Dense<T> {
        if layer.op == LayerOp::ConvBias {
            let o = layer.geom();
            let (wo, bo) = (wt.get(&layer.weight_name()), wt.get(&layer.bias_name().expect("a bias")));
            cat3 = Some(x.clone());
            return Dense::new(x.b, o.cout, x.h, x.w, T::conv(&o, x, &wo, Some(&bo)));
        }
        let n = node(wt, layer, x);
        let y = n.y.clone();
        nodes.push(n);
        y
    };
    let mut outs = evaluate(&HEAD_LAYERS, outer, apply, |parts| Dense::concat(parts));
    let z = outs.pop().expect("the head has layers");
    let cat3 = cat3.expect("the head ends in its output convolution");
    let out = mixture_forward_t(&z.data, &dn.data, &range, inputs.batch, inputs.h, inputs.w);
    Forward { nodes, cat3, z, out }
}

/// Panics with a clear message unless `head` holds every tensor of
/// [`head_tensors`] with its shape and `inputs` fit a training step.
fn check(head: &BTreeMap<String, HostTensor>, i: &StepInputs) {
    for (name, shape, _) in head_tensors() {
        let t = head
            .get(&name)
            .unwrap_or_else(|| panic!("train_step_cpu: the head has no tensor {name}"));
        assert_eq!(t.shape, shape, "train_step_cpu: {name} has shape {:?}, expected {shape:?}", t.shape);
    }
    let (b, h, w) = (i.batch, i.h, i.w);
    assert!(
        b > 0 && h % 8 == 0 && w % 8 == 0 && h >= 16 && w >= 16,
        "train_step_cpu: crops must be multiples of 8 and at least 16x16, got {w}x{h} (batch {b})"
    );
    let n = b * h * w;
    for (name, got, want) in [
        ("image", i.image.len(), 3 * n),
        ("depth", i.depth.len(), n / 4),
        ("depth_gt", i.depth_gt.len(), n),
        ("mask", i.mask.len(), n),
        ("range", i.range.len(), 2 * b),
    ] {
        assert_eq!(
            got, want,
            "train_step_cpu: {name} has {got} elements, a batch of {b} crops of {w}x{h} needs {want}"
        );
    }
    for bi in 0..b {
        let r = i.range[2 * bi + 1];
        assert!(
            r.is_finite() && r > 0.0 && i.range[2 * bi].is_finite(),
            "train_step_cpu: item {bi} has depth range (dmin {}, R {r}); R must be finite and > 0",
            i.range[2 * bi]
        );
    }
}

/// One BatchNorm layer of the step: its input and output and the batch statistics.
#[derive(Clone, Debug)]
pub struct BnLayer {
    /// The BatchNorm's PyTorch name without the leaf (`upsample_net.conv0.bn`, `upsample_net.bn64`).
    pub name: String,
    /// [B, C, H, W] of its maps.
    pub shape: [usize; 4],
    /// The convolution's output (BatchNorm input), dense.
    pub pre: Vec<f32>,
    /// After BatchNorm and ReLU.
    pub y: Vec<f32>,
    /// Batch mean and biased batch variance per channel (over all B * H * W values).
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// What [`train_step_cpu`] produced.
#[derive(Clone, Debug)]
pub struct CpuStep {
    /// The loss and its terms.
    pub terms: LossTerms,
    /// Mixture outputs [B, 8, H, W] (`head::OUTPUT_CHANNELS`, then the mode mask).
    pub out: Vec<f32>,
    /// d loss / d output [B, 7, H, W].
    pub dout: Vec<f32>,
    /// d loss / d parameter for every learnable tensor, by PyTorch name.
    pub grads: BTreeMap<String, HostTensor>,
    /// Running mean and variance of every BatchNorm after the step's update, by PyTorch name.
    pub running: BTreeMap<String, HostTensor>,
    /// Every BatchNorm layer in forward order (for inspection: statistics, ReLU decisions).
    pub layers: Vec<BnLayer>,
}

impl CpuStep {
    /// The ReLU decisions within `thresh` of the kink: per layer, how many
    /// pre-activations `z = (x - mean) / sqrt(var + eps) γ + β` (in f64 from
    /// the f32 statistics) have |z| < thresh. `head` gives γ and β.
    pub fn near_ties(&self, head: &BTreeMap<String, HostTensor>, thresh: f64) -> Vec<(String, usize)> {
        let wt = Weights(head);
        self.layers
            .iter()
            .map(|l| {
                let (gamma, beta) = (
                    wt.get::<f64>(&format!("{}.weight", l.name)),
                    wt.get::<f64>(&format!("{}.bias", l.name)),
                );
                let [_, c, h, w] = l.shape;
                let count = l
                    .pre
                    .iter()
                    .enumerate()
                    .filter(|(k, x)| {
                        let ch = k / (h * w) % c;
                        let z = (**x as f64 - l.mean[ch] as f64) / (l.var[ch] as f64 + BN_EPS as f64).sqrt() * gamma[ch] + beta[ch];
                        z.abs() < thresh
                    })
                    .count();
                (l.name.clone(), count)
            })
            .collect()
    }
}

/// Where a node's input gradient goes.
enum Dx<'a> {
    Write,
    Add(&'a mut Dense<f32>, usize),
    None,
}

/// The backward of one node from `dy` (d loss / d its output): its three
/// gradients into `grads`, and d loss / d its input as `dx` says
/// (returned for `Dx::Write`).
fn back(wt: &Weights, n: &Node<f32>, dy: &Dense<f32>, dx: Dx, grads: &mut BTreeMap<String, HostTensor>) -> Option<Dense<f32>> {
    let (b, c, h, w) = (n.pre.b, n.pre.c, n.pre.h, n.pre.w);
    let gamma = wt.get::<f32>(&format!("{}.weight", n.bn));
    let (dpre, dgamma, dbeta) = bn_backward_cpu_map(n.pre.host(), &n.y.data, &dy.data, &gamma, true);
    let dpre = Dense::new(b, c, h, w, dpre);
    let (dw, _) = conv_backward_weight_cpu(&n.geom, &n.x.data, &dpre.data, b, n.x.h, n.x.w);
    let weight_shape = n.geom.weight_shape().to_vec();
    grads.insert(n.weight.clone(), HostTensor::new(weight_shape, dw));
    grads.insert(format!("{}.weight", n.bn), HostTensor::new(vec![c], dgamma));
    grads.insert(format!("{}.bias", n.bn), HostTensor::new(vec![c], dbeta));
    let data = || conv_backward_data_cpu(&n.geom, &dpre.data, b, n.x.h, n.x.w, &wt.get::<f32>(&n.weight));
    match dx {
        Dx::Write => Some(Dense::new(b, n.x.c, n.x.h, n.x.w, data())),
        Dx::Add(target, start) => {
            target.add_channels(start, &Dense::new(b, n.x.c, n.x.h, n.x.w, data()));
            None
        }
        Dx::None => None,
    }
}

/// One train-mode step of the head on the CPU with the default loss
/// constants (SPEC 7), as `train::step::train_step` runs it on the GPU:
/// forward with batch statistics, the loss, the backward to every learnable
/// tensor and the running-statistics update (momentum 0.1). `head` holds the
/// tensors of `train::init::head_tensors()` (PyTorch names; extra entries
/// are ignored). Panics with a clear message on a missing tensor, a wrong
/// shape or inputs that do not fit the batch.
pub fn train_step_cpu(head: &BTreeMap<String, HostTensor>, inputs: &StepInputs) -> CpuStep {
    train_step_cpu_with(head, inputs, &LossConfig::default())
}

/// [`train_step_cpu`] with the loss constants `cfg`.
pub fn train_step_cpu_with(head: &BTreeMap<String, HostTensor>, inputs: &StepInputs, cfg: &LossConfig) -> CpuStep {
    check(head, inputs);
    let wt = Weights(head);
    let (b, h, w) = (inputs.batch, inputs.h, inputs.w);
    let f = forward::<f32>(&wt, inputs);
    let (terms, dout) = loss_cpu(cfg, &f.out, &inputs.depth_gt, &inputs.mask, b, h, w);
    let grads = backward(&wt, &f, inputs, &dout);
    let mut running = BTreeMap::new();
    let mut layers = Vec::new();
    for n in &f.nodes {
        let (mut rm, mut rv) = (
            wt.get::<f32>(&format!("{}.running_mean", n.bn)),
            wt.get::<f32>(&format!("{}.running_var", n.bn)),
        );
        bn_running_update_cpu(&mut rm, &mut rv, &n.mean, &n.var, b * n.pre.plane(), BN_MOMENTUM);
        running.insert(format!("{}.running_mean", n.bn), HostTensor::new(vec![n.pre.c], rm));
        running.insert(format!("{}.running_var", n.bn), HostTensor::new(vec![n.pre.c], rv));
        let shape = [b, n.pre.c, n.pre.h, n.pre.w];
        layers.push(BnLayer {
            name: n.bn.clone(),
            shape,
            pre: n.pre.data.clone(),
            y: n.y.data.clone(),
            mean: n.mean.clone(),
            var: n.var.clone(),
        });
    }
    CpuStep {
        terms,
        out: f.out,
        dout,
        grads,
        running,
        layers,
    }
}

/// The backward of `TrainGraph::record`, in its order ([`HEAD_LAYERS`] in reverse):
/// every learnable gradient. Each decoder writes the whole concatenation below it, the
/// encoder's skips add their part to the decoder's, and the inputs need no gradient.
fn backward(wt: &Weights, f: &Forward<f32>, inputs: &StepInputs, dout: &[f32]) -> BTreeMap<String, HostTensor> {
    let (b, h, w) = (inputs.batch, inputs.h, inputs.w);
    let mut g = BTreeMap::new();
    let dz = Dense::new(
        b,
        ch::Z,
        h,
        w,
        mixture_backward_cpu(&f.z.data, &f.out, &inputs.range, dout, b, h, w),
    );
    let out = out_layer();
    let o = out.geom();
    let (dwo, dbo) = conv_backward_weight_cpu(&o, &f.cat3.data, &dz.data, b, h, w);
    g.insert(out.weight_name(), HostTensor::new(o.weight_shape().to_vec(), dwo));
    g.insert(out.bias_name().expect("a bias"), HostTensor::new(vec![o.cout], dbo));
    let wo = wt.get::<f32>(&out.weight_name());
    let mut dcats: [Option<Dense<f32>>; 4] = Default::default();
    let InputGrad::Write(c) = input_grad(&HEAD_LAYERS, HEAD_LAYERS.len() - 1) else {
        unreachable!("the output convolution reads a whole concatenation")
    };
    dcats[c.0] = Some(Dense::new(b, o.cin, h, w, conv_backward_data_cpu(&o, &dz.data, b, h, w, &wo)));
    let mut pending = None;
    for (i, n) in f.nodes.iter().enumerate().rev() {
        let layer = &HEAD_LAYERS[i];
        let dy = match layer.output {
            LayerOutput::Concat(c, start) => dcats[c.0].as_ref().expect("written").channels(start..start + layer.cout),
            LayerOutput::Own => pending.take().expect("the next layer wrote this one's gradient"),
        };
        match input_grad(&HEAD_LAYERS, i) {
            InputGrad::None => _ = back(wt, n, &dy, Dx::None, &mut g),
            InputGrad::Write(c) => dcats[c.0] = back(wt, n, &dy, Dx::Write, &mut g),
            InputGrad::WriteOwn => pending = back(wt, n, &dy, Dx::Write, &mut g),
            InputGrad::Add(c, start) => {
                let target = dcats[c.0].as_mut().expect("the concatenation's reader wrote it first");
                back(wt, n, &dy, Dx::Add(target, start), &mut g);
            }
        }
    }
    g
}

/// The total loss and its discrete decisions from the same graph in f64.
#[derive(Clone, Debug)]
pub struct ForwardF64 {
    /// `[total, L_d, L_s, L_e, L_b, N, L_surf]` (as `loss_cpu_t`).
    pub terms: [f64; 7],
    /// Every ReLU decision (`y > 0`, layers in forward order) and then every
    /// mode decision: two evaluations whose decisions differ straddle a kink
    /// (ReLU) or a jump (mode selection) of the loss.
    pub decisions: Vec<bool>,
}

/// The forward and the loss of [`train_step_cpu`] in f64 (BatchNorm with
/// its batch statistics, no running update), for finite differences of the
/// f32 gradients: the f32 parameters and inputs are widened exactly.
pub fn loss_f64(head: &BTreeMap<String, HostTensor>, inputs: &StepInputs, cfg: &LossConfig) -> ForwardF64 {
    check(head, inputs);
    let (b, h, w) = (inputs.batch, inputs.h, inputs.w);
    let f = forward::<f64>(&Weights(head), inputs);
    let wide = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let (terms, _) = loss_cpu_t(cfg, &f.out, &wide(&inputs.depth_gt), &wide(&inputs.mask), b, h, w);
    let n = h * w;
    let relu = f.nodes.iter().flat_map(|nd| nd.y.data.iter().map(|&v| v > 0.0));
    let mode = (0..b).flat_map(|bi| f.out[(bi * ch::OUT + ch::MODE) * n..][..n].iter().map(|&v| v > 0.5));
    let decisions = relu.chain(mode).collect();
    ForwardF64 { terms, decisions }
}
