//! The one description of the DDL-MVS head (SPEC 4.2) and of the front end it
//! shares with PatchmatchNet's refinement: every layer's state-dict module,
//! shape, BatchNorm and skip wiring, in forward order. The inference layers
//! (ddl_head.rs, refinement.rs), the initialiser (train/init.rs) and both
//! training graphs (train/head.rs on the device, train/head_cpu.rs on the host)
//! read it; nothing else lists the layers.

use crate::error::{Error, Result};
use crate::model::weights::Weights;
use crate::nn::conv_train::ConvGeom;
use crate::nn::{Conv2d, ConvKind};

/// A tensor only DDL-MVS checkpoints have; its presence selects the DDL head.
pub const DDL_MARKER: &str = "upsample_net.mlpconv0.conv.weight";

/// Which refinement head runs after stage 1 (SPEC 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadKind {
    /// PatchmatchNet's residual refinement (SPEC 4.1).
    PatchmatchNet,
    /// DDL-MVS's mixture-density U-Net with edge output (SPEC 4.2).
    Ddl,
}

impl HeadKind {
    /// From the tensor names: DDL-MVS when its head is present.
    pub fn detect(w: &Weights) -> HeadKind {
        if w.contains(DDL_MARKER) {
            HeadKind::Ddl
        } else {
            HeadKind::PatchmatchNet
        }
    }

    /// The control flow the head's model was trained with (SPEC 3.6, 10.1):
    /// PatchmatchNet propagates at stage 3 iteration 1, DDL-MVS does not.
    pub fn propagate_stage3_first(self) -> bool {
        self == HeadKind::PatchmatchNet
    }

    pub fn name(self) -> &'static str {
        match self {
            HeadKind::PatchmatchNet => "patchmatchnet",
            HeadKind::Ddl => "ddl",
        }
    }
}

impl std::str::FromStr for HeadKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "patchmatchnet" | "pm" => Ok(HeadKind::PatchmatchNet),
            "ddl" | "ddlmvs" => Ok(HeadKind::Ddl),
            _ => Err(Error::Invalid(format!("unknown head `{s}` (patchmatchnet or ddl)"))),
        }
    }
}

/// The module every head tensor lives under in the DDL-MVS state dict.
pub const HEAD_MODULE: &str = "upsample_net";

/// What one layer of the head computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerOp {
    /// `Conv2d` without bias (`name.conv.weight` [cout, cin, k, k]), BatchNorm, ReLU.
    ConvBn,
    /// `ConvTranspose2d(k3, s2, p1, op1)` without bias (`name.weight` [cin, cout, 3, 3]),
    /// BatchNorm, ReLU.
    DeconvBn,
    /// `Conv2d` with bias (`name.weight`, `name.bias`), no BatchNorm, no activation.
    ConvBias,
}

/// One of the head's channel concatenations (index into [`CONCATS`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Concat(pub usize);

/// The shape of a concatenation: channels, and its size as a divisor of the view's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConcatShape {
    pub channels: usize,
    pub scale: usize,
}

/// The concatenations `cat0` = (deconv branch, image branch), `cat1` = (f2, u1),
/// `cat2` = (f1, u2), `cat3` = (f0, u3); every part is written by the layer whose
/// [`LayerOutput::Concat`] names it.
pub const CONCATS: [ConcatShape; 4] = [
    ConcatShape { channels: 16, scale: 1 },
    ConcatShape { channels: 128, scale: 4 },
    ConcatShape { channels: 64, scale: 2 },
    ConcatShape { channels: 32, scale: 1 },
];

/// Where a layer reads its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerInput {
    /// The reference image [3, H, W].
    Image,
    /// The normalised stage-1 depth [1, H/2, W/2].
    DepthNorm,
    /// The output of the layer before it in the table.
    Prev,
    /// A whole concatenation.
    Concat(Concat),
}

/// Where a layer writes its output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerOutput {
    /// A map of its own (read by the next layer only).
    Own,
    /// Channels `start..start + cout` of a concatenation.
    Concat(Concat, usize),
}

/// One layer of the head: its state-dict module, shape and wiring.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeadLayer {
    /// The module under [`HEAD_MODULE`] (`conv0`, `mlpdeconv6`, ...).
    pub name: &'static str,
    pub cin: usize,
    pub cout: usize,
    pub op: LayerOp,
    /// Kernel size and stride (a transposed layer is always k3, s2).
    pub k: usize,
    pub stride: usize,
    /// The BatchNorm module under [`HEAD_MODULE`], `None` for [`LayerOp::ConvBias`].
    pub bn: Option<&'static str>,
    pub input: LayerInput,
    pub output: LayerOutput,
}

impl HeadLayer {
    /// A `Conv2d` + BatchNorm `bn` + ReLU reading the previous layer into a map of its own.
    const fn conv_bn(name: &'static str, bn: &'static str, cin: usize, cout: usize, k: usize, stride: usize) -> HeadLayer {
        HeadLayer {
            name,
            cin,
            cout,
            op: LayerOp::ConvBn,
            k,
            stride,
            bn: Some(bn),
            input: LayerInput::Prev,
            output: LayerOutput::Own,
        }
    }

    /// A transposed conv + BatchNorm `bn` + ReLU reading the previous layer into a map of its own.
    const fn deconv_bn(name: &'static str, bn: &'static str, cin: usize, cout: usize) -> HeadLayer {
        HeadLayer {
            op: LayerOp::DeconvBn,
            stride: 2,
            ..HeadLayer::conv_bn(name, bn, cin, cout, 3, 1)
        }
    }

    /// A biased k x k `Conv2d` (stride 1) reading the previous layer into a map of its own.
    const fn conv_bias(name: &'static str, cin: usize, cout: usize, k: usize) -> HeadLayer {
        HeadLayer {
            op: LayerOp::ConvBias,
            bn: None,
            ..HeadLayer::conv_bn(name, "", cin, cout, k, 1)
        }
    }

    const fn reads(self, input: LayerInput) -> HeadLayer {
        HeadLayer { input, ..self }
    }

    const fn writes(self, output: LayerOutput) -> HeadLayer {
        HeadLayer { output, ..self }
    }
}

const fn into_cat(cat: usize, start: usize) -> LayerOutput {
    LayerOutput::Concat(Concat(cat), start)
}

const fn from_cat(cat: usize) -> LayerInput {
    LayerInput::Concat(Concat(cat))
}

/// The whole head in forward order: the front end shared with PatchmatchNet's refinement
/// ([`FRONT_END`]), then the U-Net ([`UNET`]). The state dict's tensors, the initialiser,
/// the inference layers and both training graphs (device and host) are read from it.
pub const HEAD_LAYERS: [HeadLayer; 15] = [
    HeadLayer::conv_bn("conv0", "conv0.bn", 3, 8, 3, 1)
        .reads(LayerInput::Image)
        .writes(into_cat(0, 8)),
    HeadLayer::conv_bn("conv1", "conv1.bn", 1, 8, 3, 1).reads(LayerInput::DepthNorm),
    HeadLayer::conv_bn("conv2", "conv2.bn", 8, 8, 3, 1),
    HeadLayer::deconv_bn("deconv", "bn", 8, 8).writes(into_cat(0, 0)),
    HeadLayer::conv_bn("mlpconv0", "mlpconv0.bn", 16, 16, 3, 1)
        .reads(from_cat(0))
        .writes(into_cat(3, 0)),
    HeadLayer::conv_bn("mlpconv1", "mlpconv1.bn", 16, 32, 5, 2),
    HeadLayer::conv_bn("mlpconv2", "mlpconv2.bn", 32, 32, 3, 1).writes(into_cat(2, 0)),
    HeadLayer::conv_bn("mlpconv3", "mlpconv3.bn", 32, 64, 5, 2),
    HeadLayer::conv_bn("mlpconv4", "mlpconv4.bn", 64, 64, 3, 1).writes(into_cat(1, 0)),
    HeadLayer::conv_bn("mlpconv5", "mlpconv5.bn", 64, 128, 5, 2),
    HeadLayer::conv_bn("mlpconv6", "mlpconv6.bn", 128, 128, 3, 1),
    HeadLayer::deconv_bn("mlpdeconv6", "bn64", 128, 64).writes(into_cat(1, 64)),
    HeadLayer::deconv_bn("mlpdeconv4", "bn32", 128, 32)
        .reads(from_cat(1))
        .writes(into_cat(2, 32)),
    HeadLayer::deconv_bn("mlpdeconv3", "bn16", 64, 16)
        .reads(from_cat(2))
        .writes(into_cat(3, 16)),
    HeadLayer::conv_bias("mlpconvOut", 32, 6, 1).reads(from_cat(3)),
];

/// How many of [`HEAD_LAYERS`] form the front end (conv0, conv1, conv2, deconv + bn).
const FRONT_LEN: usize = 4;

/// The front end: conv0 (image), conv1, conv2 (depth), deconv + bn (depth, up to full size).
pub const FRONT_END: &[HeadLayer] = HEAD_LAYERS.split_at(FRONT_LEN).0;

/// The U-Net on `cat0`: mlpconv0..6, the three decoders, mlpconvOut.
pub const UNET: &[HeadLayer] = HEAD_LAYERS.split_at(FRONT_LEN).1;

impl HeadLayer {
    /// The convolution's kind (padding k / 2, no dilation).
    pub fn kind(&self) -> ConvKind {
        match self.op {
            LayerOp::DeconvBn => ConvKind::Transposed,
            LayerOp::ConvBn | LayerOp::ConvBias => ConvKind::Conv {
                k: self.k,
                stride: self.stride,
                pad: self.k / 2,
                dil: 1,
            },
        }
    }

    /// The layer's shape as the training kernels take it (a bias for [`LayerOp::ConvBias`]).
    pub fn geom(&self) -> ConvGeom {
        ConvGeom {
            cin: self.cin,
            cout: self.cout,
            kind: self.kind(),
            bias: self.op == LayerOp::ConvBias,
        }
    }

    /// `upsample_net.<name>`.
    pub fn module(&self) -> String {
        format!("{HEAD_MODULE}.{}", self.name)
    }

    /// The state-dict name of the weight.
    pub fn weight_name(&self) -> String {
        match self.op {
            LayerOp::ConvBn => format!("{HEAD_MODULE}.{}.conv.weight", self.name),
            LayerOp::DeconvBn | LayerOp::ConvBias => format!("{HEAD_MODULE}.{}.weight", self.name),
        }
    }

    /// The state-dict name of the bias (only [`LayerOp::ConvBias`] has one).
    pub fn bias_name(&self) -> Option<String> {
        (self.op == LayerOp::ConvBias).then(|| format!("{HEAD_MODULE}.{}.bias", self.name))
    }

    /// The BatchNorm's module with the prefix (`upsample_net.conv0.bn`, `upsample_net.bn64`).
    pub fn bn_module(&self) -> Option<String> {
        self.bn.map(|bn| format!("{HEAD_MODULE}.{bn}"))
    }

    /// The weight's PyTorch shape: [cout, cin, k, k], or [cin, cout, k, k] when transposed.
    pub fn weight_shape(&self) -> [usize; 4] {
        let (ci, co, k) = (self.cin, self.cout, self.k);
        match self.op {
            LayerOp::DeconvBn => [ci, co, k, k],
            LayerOp::ConvBn | LayerOp::ConvBias => [co, ci, k, k],
        }
    }

    /// The layer with its parameters (BatchNorm folded) from `w`.
    pub fn load(&self, w: &Weights) -> Result<Conv2d> {
        let module = self.module();
        match (self.op, self.bn_module()) {
            (LayerOp::ConvBn, _) => w.conv_bn_relu(&module, self.cin, self.cout, self.k, self.stride),
            (LayerOp::DeconvBn, Some(bn)) => w.deconv_bn_relu(&module, &bn, self.cin, self.cout),
            (LayerOp::DeconvBn, None) => unreachable!("a transposed layer of the head always has a BatchNorm"),
            (LayerOp::ConvBias, _) => w.conv(&module, self.cin, self.cout, self.kind(), true),
        }
    }
}

/// Evaluates `layers` (a run of [`HEAD_LAYERS`]) along the table's wiring on the host.
/// `apply(i, layer, x)` computes the output of `layers[i]` from its input; `concat(parts)`
/// joins a concatenation from its parts in channel order; `outer(input)` gives what comes
/// from outside the run: the image, the depth, and a concatenation none of whose parts the
/// run computes. Returns every layer's output, in order.
pub fn evaluate<T>(
    layers: &[HeadLayer],
    outer: impl Fn(LayerInput) -> T,
    mut apply: impl FnMut(usize, &HeadLayer, &T) -> T,
    concat: impl Fn(&[&T]) -> T,
) -> Vec<T> {
    let mut outs: Vec<T> = Vec::with_capacity(layers.len());
    for (i, l) in layers.iter().enumerate() {
        let joined;
        let x = match l.input {
            LayerInput::Prev => &outs[i - 1],
            LayerInput::Concat(cat) => {
                let mut parts: Vec<(usize, &T)> = layers[..i]
                    .iter()
                    .zip(&outs)
                    .filter_map(|(p, y)| match p.output {
                        LayerOutput::Concat(c, start) if c == cat => Some((start, y)),
                        _ => None,
                    })
                    .collect();
                parts.sort_by_key(|&(start, _)| start);
                let parts: Vec<&T> = parts.into_iter().map(|(_, y)| y).collect();
                joined = if parts.is_empty() { outer(l.input) } else { concat(&parts) };
                &joined
            }
            LayerInput::Image | LayerInput::DepthNorm => {
                joined = outer(l.input);
                &joined
            }
        };
        let y = apply(i, l, x);
        outs.push(y);
    }
    outs
}

/// Where a backward pass, which runs [`HEAD_LAYERS`] in reverse, sends the gradient of a
/// layer's input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputGrad {
    /// Nowhere: the input is the image or the depth.
    None,
    /// Written whole as the gradient of a concatenation.
    Write(Concat),
    /// Written into a map of its own: the gradient of the previous layer's output.
    WriteOwn,
    /// Added into channels `start..` of a concatenation's gradient: the previous layer's
    /// output lies there and the layer reading the whole concatenation wrote it first.
    Add(Concat, usize),
}

/// [`InputGrad`] of `layers[i]`.
pub fn input_grad(layers: &[HeadLayer], i: usize) -> InputGrad {
    match layers[i].input {
        LayerInput::Image | LayerInput::DepthNorm => InputGrad::None,
        LayerInput::Concat(cat) => InputGrad::Write(cat),
        LayerInput::Prev => match layers[i - 1].output {
            LayerOutput::Own => InputGrad::WriteOwn,
            LayerOutput::Concat(cat, start) => InputGrad::Add(cat, start),
        },
    }
}
