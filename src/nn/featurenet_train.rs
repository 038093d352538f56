//! FeatureNet (SPEC 2) in training mode (issue 19, docs/training-full.md):
//! the forward with train-mode BatchNorm and the backward from the three
//! output feature maps to every FeatureNet parameter.
//!
//! One [`record_featurenet_forward`] is one call of the original's
//! FeatureNet on a batch of `B` images of one view: each of the 11
//! ConvBnReLU layers takes its batch statistics over `B x H x W` of that call
//! and, when asked, updates its running statistics once (momentum 0.1,
//! unbiased variance). The five calls of a training step (one per view) are
//! five forwards; `num_batches_tracked` is left to the caller.
//!
//! [`layers`] is the one description of the network (the 11 ConvBnReLU
//! layers, then `output1`, `inner1`, `output2`, `inner2`, `output3`), read by
//! the GPU forward and backward and by the CPU twin ([`featurenet_forward_t`],
//! [`featurenet_backward_t`], generic over [`Real`]); [`TOP_DOWN`] is the
//! feature pyramid's wiring. The layers reuse `mlp_train`'s train-layer
//! helpers (ConvBnReLU forward and backward over `conv_train` and
//! `batchnorm`); the FPN additions are the bilinear x2 upsampling (the
//! inference `resize` kernel, accumulating) and its backward
//! (`upsample2_bwd`). Maps are planar `[B, C, H, W]` ([`Fmap`]), the outputs
//! too (the inference FeatureNet writes channel-interleaved maps). No float
//! atomics: every sum is a fixed-order reduction or gather, so a call gives
//! the same bits each run.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::nn::Shaped;
use crate::nn::conv_train::{ConvGeom, conv_backward_t, conv_forward_t};
use crate::nn::fmap::{Fmap, ParamSlice};
use crate::nn::mixture::Real;
use crate::nn::mlp_train::in_module;
use crate::nn::mlp_train::{
    MlpHost, MlpHostLayer, MlpHostNode, MlpLayerGrads, MlpLayerParams, MlpNode, MlpTensor, TrainLayer, back_conv_bn, back_conv_plain,
    bn_relu_bwd_t, bn_relu_t, check_layers, check_map, record_conv_bn, record_conv_plain,
};
use crate::nn::resize::{
    Filter, Planes, Resampling, Upsample2Bwd, record_resize_planes, record_upsample2_bwd, upsample2_bwd_t, upsample2_t,
};

const FORWARD: &str = "featurenet_forward";
const BACKWARD: &str = "featurenet_backward";
/// Elements a map may hold: `div_rt` (common.wgsl) decodes indices below 2^28.
const MAX_ELEMENTS: usize = 1 << 28;

// ---- the network's description ---------------------------------------------------------

/// (in, out, kernel, stride) of conv0..conv10 (ConvBnReLU, padding k / 2).
pub const CONVS: [(usize, usize, usize, usize); 11] = [
    (3, 8, 3, 1),
    (8, 8, 3, 1),
    (8, 16, 5, 2),
    (16, 16, 3, 1),
    (16, 16, 3, 1),
    (16, 32, 5, 2),
    (32, 32, 3, 1),
    (32, 32, 3, 1),
    (32, 64, 5, 2),
    (64, 64, 3, 1),
    (64, 64, 3, 1),
];

/// The feature pyramid's 1x1 convolutions: (module, in, out, bias), in [`layers`]' order.
pub const FPN_CONVS: [(&str, usize, usize, bool); 5] = [
    ("output1", 64, 64, false),
    ("inner1", 32, 64, true),
    ("output2", 64, 32, false),
    ("inner2", 16, 64, true),
    ("output3", 64, 16, false),
];

const CONV_NAMES: [&str; 11] = [
    "feature.conv0",
    "feature.conv1",
    "feature.conv2",
    "feature.conv3",
    "feature.conv4",
    "feature.conv5",
    "feature.conv6",
    "feature.conv7",
    "feature.conv8",
    "feature.conv9",
    "feature.conv10",
];
const FPN_NAMES: [&str; 5] = [
    "feature.output1",
    "feature.inner1",
    "feature.output2",
    "feature.inner2",
    "feature.output3",
];

/// One level of the top-down path, coarse to fine ([`TOP_DOWN`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Level {
    /// The PatchMatch stage whose features the level gives (3, 2, 1).
    pub stage: usize,
    /// The ConvBnReLU layer whose output is the level's lateral input.
    pub tap: usize,
    /// The 1x1 `inner` convolution on the tap (index into [`layers`]), whose
    /// output the coarser level's map is added to, upsampled; `None` at the
    /// top, where the level's map is the tap itself.
    pub inner: Option<usize>,
    /// The level's output convolution (index into [`layers`]).
    pub output: usize,
}

/// SPEC 2's top-down path: `F3 = output1(c10)`, `t2 = up(c10) + inner1(c7)`,
/// `F2 = output2(t2)`, `t1 = up(t2) + inner2(c4)`, `F1 = output3(t1)`.
pub const TOP_DOWN: [Level; 3] = [
    Level {
        stage: 3,
        tap: 10,
        inner: None,
        output: 11,
    },
    Level {
        stage: 2,
        tap: 7,
        inner: Some(12),
        output: 13,
    },
    Level {
        stage: 1,
        tap: 4,
        inner: Some(14),
        output: 15,
    },
];

/// Every layer: conv0..conv10 (ConvBnReLU), then [`FPN_CONVS`], named as in
/// the state dict (`feature.conv3`, `feature.inner1`, ...).
pub fn layers() -> Vec<TrainLayer> {
    let convs = CONVS.iter().zip(CONV_NAMES).map(|(&(ci, co, k, s), name)| TrainLayer {
        name,
        geom: ConvGeom::conv(ci, co, k, s, k / 2, false),
        bn: true,
    });
    let fpn = FPN_CONVS.iter().zip(FPN_NAMES).map(|(&(_, ci, co, bias), name)| TrainLayer {
        name,
        geom: ConvGeom::conv(ci, co, 1, 1, 0, bias),
        bn: false,
    });
    convs.chain(fpn).collect()
}

/// Every parameter tensor, layer by layer (the packed parameter layout).
pub fn tensors() -> Vec<MlpTensor> {
    layers().iter().flat_map(TrainLayer::tensors).collect()
}

/// The learnable tensors (the packed gradient layout, and [`MlpHost`]'s order).
pub fn learnable() -> Vec<MlpTensor> {
    tensors().into_iter().filter(|t| t.learnable).collect()
}

// ---- parameters on the device -----------------------------------------------------------

/// FeatureNet's parameters on the device, one entry per layer of [`layers`].
pub struct FeatParams {
    pub layers: Vec<MlpLayerParams>,
}

/// FeatureNet's gradients on the device (overwritten by [`record_featurenet_backward`]).
pub struct FeatGrads {
    pub layers: Vec<MlpLayerGrads>,
}

const MODULE: &str = "featurenet_train";

fn invalid<T>(msg: String) -> Result<T> {
    Err(Error::Invalid(format!("{MODULE}: {msg}")))
}

/// One entry per layer, `make(layer, get)` with `get` handing out the slices
/// `slice(name, len)` of the layer's tensors among `ts`; an error names the
/// first tensor `slice` does not give.
fn per_layer<L>(
    ts: Vec<MlpTensor>,
    mut slice: impl FnMut(&str, usize) -> Option<ParamSlice>,
    make: impl Fn(&TrainLayer, &mut dyn FnMut(&MlpTensor) -> ParamSlice) -> L,
) -> Result<Vec<L>> {
    let mut m = BTreeMap::new();
    for t in ts {
        let Some(s) = slice(&t.name, t.len) else {
            return invalid(format!("tensor `{}` is missing", t.name));
        };
        m.insert(t.name, s);
    }
    let mut get = |t: &MlpTensor| m.remove(&t.name).expect("collected");
    Ok(layers().iter().map(|l| make(l, &mut get)).collect())
}

impl FeatParams {
    /// The parameters from `slice(name, len)` for every tensor of [`tensors`]
    /// (state-dict names, e.g. `feature.conv3.bn.running_var`); an error names a missing one.
    pub fn new(slice: impl FnMut(&str, usize) -> Option<ParamSlice>) -> Result<FeatParams> {
        let layers = per_layer(tensors(), slice, |l, get| l.params(get))?;
        Ok(FeatParams { layers })
    }

    /// The packed layout: [`tensors`] one after another in `buf` from `offset` on.
    pub fn packed(buf: &Arc<GpuBuffer>, offset: usize) -> FeatParams {
        FeatParams::new(packed_slices(buf, offset)).expect("a packed layout has every tensor")
    }

    fn check(&self) -> Result<()> {
        check_layers("parameters", &layers(), &self.layers, TrainLayer::check_params).map_err(in_module(MODULE))
    }
}

impl FeatGrads {
    /// The gradients from `slice(name, len)` for every tensor of [`learnable`].
    pub fn new(slice: impl FnMut(&str, usize) -> Option<ParamSlice>) -> Result<FeatGrads> {
        let layers = per_layer(learnable(), slice, |l, get| l.grads(get))?;
        Ok(FeatGrads { layers })
    }

    /// The packed layout: [`learnable`] one after another in `buf` from `offset` on.
    pub fn packed(buf: &Arc<GpuBuffer>, offset: usize) -> FeatGrads {
        FeatGrads::new(packed_slices(buf, offset)).expect("a packed layout has every tensor")
    }

    fn check(&self) -> Result<()> {
        check_layers("gradients", &layers(), &self.layers, TrainLayer::check_grads).map_err(in_module(MODULE))
    }
}

/// Slices of `buf` one after another from `offset` on, in the order they are asked for.
fn packed_slices(buf: &Arc<GpuBuffer>, offset: usize) -> impl FnMut(&str, usize) -> Option<ParamSlice> + '_ {
    let mut at = offset;
    move |_, len| {
        at += len;
        Some(ParamSlice::new(buf.clone(), at - len, len))
    }
}

// ---- checks ---------------------------------------------------------------------------------

/// Errors unless `image` is a `[B, 3, H, W]` batch that FeatureNet takes:
/// H and W multiples of 8, more than one value per channel at 1/8 size, and
/// its largest map (`t1`, `[B, 64, H/2, W/2]`) within one binding of `gpu`.
fn check_image(gpu: &Gpu, image: &Fmap) -> Result<()> {
    let (b, h, w) = (image.b, image.h, image.w);
    if image.c != 3 || b == 0 {
        return invalid(format!("`image` is [{b}, {}, {h}, {w}], expected [B, 3, H, W]", image.c));
    }
    if h == 0 || w == 0 || !h.is_multiple_of(8) || !w.is_multiple_of(8) {
        return invalid(format!("`image` is {w}x{h}: H and W must be multiples of 8"));
    }
    if b * (h / 8) * (w / 8) < 2 {
        return invalid(format!(
            "train-mode BatchNorm needs more than one value per channel; `image` [{b}, 3, {h}, {w}] has 1 at 1/8 size"
        ));
    }
    if 16 * b * h * w >= MAX_ELEMENTS {
        return invalid(format!("`image` [{b}, 3, {h}, {w}] is over the kernels' index range"));
    }
    let (big, limit) = (64 * (b * h * w) as u64, gpu.max_binding_bytes());
    if big > limit {
        return invalid(format!(
            "`image` [{b}, 3, {h}, {w}] needs {} MiB in one binding, the device allows {} MiB: use smaller images or batches",
            big >> 20,
            limit >> 20
        ));
    }
    check_map("image", image, (b, 3, h, w)).map_err(in_module(MODULE))
}

/// The `[B, C, H, W]` shape of the stage-`s` features of a `[B, 3, H, W]` batch.
fn feature_shape(b: usize, (h, w): (usize, usize), stage: usize) -> (usize, usize, usize, usize) {
    let c = [16, 32, 64][stage - 1];
    (b, c, h >> stage, w >> stage)
}

// ---- the GPU forward and backward ---------------------------------------------------------

/// A forward call: a batch of images `[B, 3, H, W]` of one view, the
/// parameters, the running statistics updated when `update_running`.
pub struct FeatForward<'a> {
    pub image: &'a Fmap,
    pub params: &'a FeatParams,
    pub update_running: bool,
}

/// What the backward needs of a forward, and the features. The image must
/// not change before the backward.
pub struct FeatTape {
    pub b: usize,
    /// The image's size.
    pub hw: (usize, usize),
    /// conv0..conv10, each with its input, pre-activation, output and statistics.
    pub nodes: Vec<MlpNode>,
    /// The map of each [`TOP_DOWN`] level (`c10`, `t2`, `t1`).
    pub levels: Vec<Fmap>,
    /// The features of stages 1, 2, 3: `[B, 16, H/2, W/2]`, `[B, 32, H/4, W/4]`, `[B, 64, H/8, W/8]`.
    pub out: [Fmap; 3],
}

/// A dense map at offset 0 as a `[B * C, H, W]` stack of planes.
fn planes(f: &Fmap) -> GpuTensor {
    assert!(f.offset == 0 && f.is_dense(), "featurenet_train: an internal map is dense");
    GpuTensor {
        buffer: f.buf.clone(),
        shape: vec![f.b * f.c, f.h, f.w],
    }
}

/// Records `fine += up2_bilinear(coarse)` (align_corners=False).
fn record_up_add(gpu: &Gpu, list: &mut CommandList, coarse: &Fmap, fine: &Fmap) {
    let (src, dst) = (planes(coarse), planes(fine));
    let how = Resampling {
        filter: Filter::Bilinear,
        accumulate: true,
    };
    let input = Planes::of(&src, src.shape[0], (coarse.h, coarse.w));
    record_resize_planes(gpu, list, input, &dst, (fine.h, fine.w), how);
}

/// Records FeatureNet's train-mode forward on `a.image`.
pub fn record_featurenet_forward(gpu: &Gpu, list: &mut CommandList, a: &FeatForward) -> Result<FeatTape> {
    check_image(gpu, a.image)?;
    a.params.check()?;
    let (ls, ps) = (layers(), &a.params.layers);
    let mut nodes: Vec<MlpNode> = Vec::new();
    for (l, p) in ls.iter().zip(ps).take(CONVS.len()) {
        let x = nodes.last().map_or(a.image, |n| &n.y).clone();
        nodes.push(record_conv_bn(gpu, list, FORWARD, (&l.geom, p), &x, a.update_running));
    }
    let mut levels: Vec<Fmap> = Vec::new();
    let mut out = Vec::new();
    for lv in TOP_DOWN {
        let lateral = &nodes[lv.tap].y;
        let t = match (lv.inner, levels.last()) {
            (Some(i), Some(coarse)) => {
                let t = record_conv_plain(gpu, list, FORWARD, (&ls[i].geom, &ps[i]), lateral);
                record_up_add(gpu, list, coarse, &t);
                t
            }
            _ => lateral.clone(),
        };
        out.push(record_conv_plain(gpu, list, FORWARD, (&ls[lv.output].geom, &ps[lv.output]), &t));
        levels.push(t);
    }
    let [f3, f2, f1]: [Fmap; 3] = out.try_into().unwrap_or_else(|_| unreachable!("three levels"));
    Ok(FeatTape {
        b: a.image.b,
        hw: (a.image.h, a.image.w),
        nodes,
        levels,
        out: [f1, f2, f3],
    })
}

/// A backward call: from `dout[s - 1] = dL/dF_s` (the tape's `out` shapes) to
/// every gradient (overwritten). `params` must be the forward's; the image
/// gets no gradient.
pub struct FeatBackward<'a> {
    pub tape: &'a FeatTape,
    pub dout: [&'a Fmap; 3],
    pub params: &'a FeatParams,
    pub grads: &'a FeatGrads,
}

fn check_backward(a: &FeatBackward) -> Result<()> {
    a.params.check()?;
    a.grads.check()?;
    for (s, d) in (1..=3).zip(a.dout) {
        check_map(&format!("dout (stage {s})"), d, feature_shape(a.tape.b, a.tape.hw, s)).map_err(in_module(MODULE))?;
    }
    Ok(())
}

/// A fresh map of `f`'s shape.
fn like(gpu: &Gpu, f: &Fmap) -> Fmap {
    Fmap::new(gpu, f.b, f.c, f.h, f.w)
}

/// Records the backward: the top-down path fine to coarse (output
/// convolutions, the upsampling's backward added to the coarser level, the
/// inner convolutions), then conv10..conv0, each tap's gradient the sum of
/// its FPN part (written first) and the next layer's (added).
pub fn record_featurenet_backward(gpu: &Gpu, list: &mut CommandList, a: &FeatBackward) -> Result<()> {
    check_backward(a)?;
    let (ls, tape, ps, gs) = (layers(), a.tape, &a.params.layers, &a.grads.layers);
    let mut dtap: Vec<Option<Fmap>> = vec![None; CONVS.len()];
    let mut finer: Option<Fmap> = None;
    for (lv, t) in TOP_DOWN.iter().zip(&tape.levels).rev() {
        let o = lv.output;
        let dt = like(gpu, t);
        back_conv_plain(gpu, list, BACKWARD, (&ls[o].geom, &ps[o], &gs[o]), (t, a.dout[lv.stage - 1]), &dt);
        if let Some(f) = &finer {
            let up = Upsample2Bwd {
                dout: &planes(f),
                din: &planes(&dt),
                planes: dt.b * dt.c,
                h: dt.h,
                w: dt.w,
                accumulate: true,
            };
            record_upsample2_bwd(gpu, list, &up)?;
        }
        dtap[lv.tap] = Some(match lv.inner {
            Some(i) => {
                let lateral = &tape.nodes[lv.tap].y;
                let d = like(gpu, lateral);
                back_conv_plain(gpu, list, BACKWARD, (&ls[i].geom, &ps[i], &gs[i]), (lateral, &dt), &d);
                d
            }
            None => dt.clone(),
        });
        finer = Some(dt);
    }
    let mut dy = dtap[CONVS.len() - 1].take().expect("the top level's tap");
    for i in (0..CONVS.len()).rev() {
        let n = &tape.nodes[i];
        let target = (i > 0).then(|| match dtap[i - 1].take() {
            Some(d) => (d, true),
            None => (like(gpu, &n.x), false),
        });
        let (to, accumulate) = (target.as_ref().map(|t| &t.0), target.as_ref().is_some_and(|t| t.1));
        back_conv_bn(gpu, list, BACKWARD, (&ls[i].geom, n), (&ps[i], &gs[i]), &dy, (to, accumulate));
        match target {
            Some((d, _)) => dy = d,
            None => break,
        }
    }
    Ok(())
}

// ---- CPU twin (dense [B, C, H, W]) ----------------------------------------------------------

/// The packed learnable values ([`learnable`]'s order) as host layers.
pub fn host_params<T: Real>(flat: &[T]) -> MlpHost<T> {
    let mut at = 0;
    let mut take = |n: usize| {
        at += n;
        flat[at - n..at].to_vec()
    };
    MlpHost {
        layers: layers().iter().map(|l| l.host(&mut take)).collect(),
    }
}

/// The twin's forward: the nodes (batch mean and biased variance, for the
/// running update), the level maps and the features of stages 1, 2, 3.
#[derive(Clone, Debug)]
pub struct FeatHostTape<T> {
    pub b: usize,
    /// The input size of conv0..conv10.
    pub sizes: Vec<(usize, usize)>,
    pub nodes: Vec<MlpHostNode<T>>,
    pub levels: Vec<Vec<T>>,
    pub out: [Vec<T>; 3],
}

impl<T> FeatHostTape<T> {
    /// `(b, h, w)` of ConvBnReLU layer `i`'s output.
    pub fn out_size(&self, i: usize) -> (usize, usize, usize) {
        let (oh, ow) = layers()[i].geom.out_size(self.sizes[i].0, self.sizes[i].1);
        (self.b, oh, ow)
    }
}

fn bias_of<T>(l: &MlpHostLayer<T>) -> Option<&[T]> {
    (!l.bias.is_empty()).then_some(&l.bias[..])
}

/// CPU twin of [`record_featurenet_forward`] on `image [b, 3, h, w]`.
pub fn featurenet_forward_t<T: Real>(prm: &MlpHost<T>, image: &[T], (b, h, w): (usize, usize, usize)) -> FeatHostTape<T> {
    assert_eq!(image.len(), b * 3 * h * w, "featurenet cpu: image is not [b, 3, h, w]");
    let ls = layers();
    let (mut nodes, mut sizes) = (Vec::<MlpHostNode<T>>::new(), vec![]);
    let mut hw = (h, w);
    for (l, p) in ls.iter().zip(&prm.layers).take(CONVS.len()) {
        let x = nodes.last().map_or(image, |n| &n.y).to_vec();
        let pre = conv_forward_t(&l.geom, &x, (b, hw.0, hw.1), &p.weight, None);
        sizes.push(hw);
        hw = l.geom.out_size(hw.0, hw.1);
        let [y, mean, var, invstd] = bn_relu_t(&pre, &p.gamma, &p.beta, (b, l.geom.cout, hw.0 * hw.1));
        nodes.push(MlpHostNode {
            x,
            pre,
            y,
            mean,
            var,
            invstd,
        });
    }
    let mut tape = FeatHostTape {
        b,
        sizes,
        nodes,
        levels: vec![],
        out: [vec![], vec![], vec![]],
    };
    for lv in TOP_DOWN {
        let (_, th, tw) = tape.out_size(lv.tap);
        let lateral = &tape.nodes[lv.tap].y;
        let t = match (lv.inner, tape.levels.last()) {
            (Some(i), Some(coarse)) => {
                let p = &prm.layers[i];
                let t = conv_forward_t(&ls[i].geom, lateral, (b, th, tw), &p.weight, bias_of(p));
                let up = upsample2_t(coarse, b * 64, th / 2, tw / 2);
                t.iter().zip(up).map(|(&a, u)| a + u).collect()
            }
            _ => lateral.clone(),
        };
        let p = &prm.layers[lv.output];
        tape.out[lv.stage - 1] = conv_forward_t(&ls[lv.output].geom, &t, (b, th, tw), &p.weight, None);
        tape.levels.push(t);
    }
    tape
}

/// A plain layer's gradients (the bias only when the layer has one).
fn plain_grads<T>(l: &TrainLayer, weight: Vec<T>, db: Vec<T>) -> MlpHostLayer<T> {
    MlpHostLayer {
        weight,
        bias: if l.geom.bias { db } else { vec![] },
        gamma: vec![],
        beta: vec![],
    }
}

/// CPU twin of [`record_featurenet_backward`]: the gradients of every layer
/// from `dout[s - 1] = dL/dF_s` (dense, the tape's `out` shapes).
pub fn featurenet_backward_t<T: Real>(prm: &MlpHost<T>, tape: &FeatHostTape<T>, dout: [&[T]; 3]) -> MlpHost<T> {
    let ls = layers();
    let mut grads: Vec<Option<MlpHostLayer<T>>> = vec![None; ls.len()];
    let mut dtap: Vec<Option<Vec<T>>> = vec![None; CONVS.len()];
    let mut finer: Option<Vec<T>> = None;
    for (lv, t) in TOP_DOWN.iter().zip(&tape.levels).rev() {
        let (o, size) = (lv.output, tape.out_size(lv.tap));
        let [mut dt, dw, db] = conv_backward_t(&ls[o].geom, t, dout[lv.stage - 1], size, &prm.layers[o].weight);
        grads[o] = Some(plain_grads(&ls[o], dw, db));
        if let Some(f) = &finer {
            upsample2_bwd_t(f, size.0 * 64, (size.1, size.2), true, &mut dt);
        }
        dtap[lv.tap] = Some(match lv.inner {
            Some(i) => {
                let [d, dw, db] = conv_backward_t(&ls[i].geom, &tape.nodes[lv.tap].y, &dt, size, &prm.layers[i].weight);
                grads[i] = Some(plain_grads(&ls[i], dw, db));
                d
            }
            None => dt.clone(),
        });
        finer = Some(dt);
    }
    let mut dy = dtap[CONVS.len() - 1].take().expect("the top level's tap");
    for i in (0..CONVS.len()).rev() {
        let (l, n, p) = (&ls[i], &tape.nodes[i], &prm.layers[i]);
        let (b, oh, ow) = tape.out_size(i);
        let [dpre, gamma, beta] = bn_relu_bwd_t(n, &p.gamma, &dy, (b, l.geom.cout, oh * ow));
        let (ih, iw) = tape.sizes[i];
        let [dx, weight, _] = conv_backward_t(&l.geom, &n.x, &dpre, (b, ih, iw), &p.weight);
        grads[i] = Some(MlpHostLayer {
            weight,
            bias: vec![],
            gamma,
            beta,
        });
        dy = match i.checked_sub(1).and_then(|j| dtap[j].take()) {
            Some(d) => d.iter().zip(&dx).map(|(&a, &b)| a + b).collect(),
            None => dx,
        };
    }
    MlpHost {
        layers: grads.into_iter().map(|g| g.expect("every layer has gradients")).collect(),
    }
}
