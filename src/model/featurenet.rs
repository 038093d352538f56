//! FeatureNet with its feature pyramid (SPEC 2): 1/2, 1/4 and 1/8 size
//! features, written channel-interleaved ([H, W, C]) for the samplers.

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuTensor};
use crate::model::tiling::{Flush, Tile};
use crate::model::weights::Weights;
use crate::nn::GpuConv;
use crate::nn::Shaped;
use crate::nn::conv::View;
use crate::nn::featurenet_train::FPN_CONVS;
use crate::nn::rect::{PlaneSet, Rect, RectCopy, record_copy_rect, record_crop};
use crate::nn::resize::{Filter, Planes, Resampling, record_resize_planes};
use crate::nn::{Conv2d, ConvCall, ConvKind};

/// The three pyramid levels of one image, resident on the device.
pub struct FeatureMaps {
    /// `[H/2, W/2, 16]`, `[H/4, W/4, 32]`, `[H/8, W/8, 64]`.
    pub levels: [GpuTensor; 3],
    /// Stage-0 (image) size the features were computed at.
    pub height: usize,
    pub width: usize,
}

impl FeatureMaps {
    /// Level of PatchMatch stage `s` (1, 2 or 3).
    pub fn stage(&self, s: usize) -> &GpuTensor {
        &self.levels[s - 1]
    }
    pub fn bytes(&self) -> u64 {
        self.levels.iter().map(|t| t.bytes()).sum()
    }
}

pub struct FeatureNet {
    convs: Vec<GpuConv>,
    output1: GpuConv,
    inner1: GpuConv,
    output2: GpuConv,
    /// inner2 as two halves of 32 output channels: the 64-channel half-size
    /// FPN map is kept as two buffers, so that it fits WebGPU's 128 MiB
    /// binding limit up to 2048x1536 (PatchmatchNet's Tanks setting).
    inner2: [GpuConv; 2],
    output3: GpuConv,
}

/// (in, out, kernel, stride) of conv0..conv10.
pub use crate::nn::featurenet_train::CONVS as LAYERS;

const ONE: ConvKind = ConvKind::Conv {
    k: 1,
    stride: 1,
    pad: 0,
    dil: 1,
};

impl FeatureNet {
    pub fn layers(w: &Weights) -> Result<Vec<Conv2d>> {
        let mut v = Vec::new();
        for (i, &(ci, co, k, s)) in LAYERS.iter().enumerate() {
            v.push(w.conv_bn_relu(&format!("feature.conv{i}"), ci, co, k, s)?);
        }
        for (name, ci, co, bias) in FPN_CONVS {
            v.push(w.conv(&format!("feature.{name}"), ci, co, ONE, bias)?);
        }
        Ok(v)
    }

    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        let mut host = Self::layers(w)?;
        let output3 = host.pop().unwrap().to_gpu(gpu);
        let inner2 = host.pop().unwrap();
        let inner2 = [
            inner2.output_channels(0..32).to_gpu(gpu),
            inner2.output_channels(32..64).to_gpu(gpu),
        ];
        let mut layers: Vec<GpuConv> = host.iter().map(|c| c.to_gpu(gpu)).collect();
        let output2 = layers.pop().unwrap();
        let inner1 = layers.pop().unwrap();
        let output1 = layers.pop().unwrap();
        Ok(FeatureNet {
            convs: layers,
            output1,
            inner1,
            output2,
            inner2,
            output3,
        })
    }

    /// Records FeatureNet on `image` window by window (`tiles`, from
    /// [`crate::model::tiling::plan_features`]), pasting each window's interior of the three
    /// levels into full-size maps, and handing the list to `flush` after each window.
    pub fn record_tiled(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        image: &GpuTensor,
        tiles: &[Tile],
        flush: Option<Flush>,
    ) -> Result<FeatureMaps> {
        let (h, w) = (image.shape[1], image.shape[2]);
        let levels = [(2, 16), (4, 32), (8, 64)].map(|(s, c)| gpu.tensor(&[h / s, w / s, c]));
        for t in tiles {
            let crop = record_crop(gpu, list, "tile", PlaneSet::of(image, (h, w)), 3, t.src);
            let part = self.record(gpu, list, &crop);
            for (full, win) in levels.iter().zip(&part.levels) {
                paste_hwc(gpu, list, t, win, full);
            }
            if let Some(f) = flush {
                f(list)?;
                list.dispatches.clear();
            }
        }
        Ok(FeatureMaps {
            levels,
            height: h,
            width: w,
        })
    }

    /// Records FeatureNet on a planar `[3, H, W]` image (H, W multiples of 8).
    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, image: &GpuTensor) -> FeatureMaps {
        let (h, w) = (image.shape[1], image.shape[2]);
        let mut x = image.clone();
        let (mut ch, mut cw) = (h, w);
        let mut taps = Vec::new(); // c4, c7, c10 with sizes
        for (i, conv) in self.convs.iter().enumerate() {
            let (oh, ow) = conv.layer.out_size(ch, cw);
            let y = gpu.tensor(&[conv.layer.cout, oh, ow]);
            conv.record(gpu, list, View::chw(&x), ch, cw, View::chw(&y));
            x = y;
            (ch, cw) = (oh, ow);
            if i == 4 || i == 7 || i == 10 {
                taps.push((x.clone(), ch, cw));
            }
        }
        let (c4, h2, w2) = taps[0].clone();
        let (c7, h4, w4) = taps[1].clone();
        let (c10, h8, w8) = taps[2].clone();
        let f3 = gpu.tensor(&[h8, w8, 64]);
        self.output1.record(gpu, list, View::chw(&c10), h8, w8, View::hwc(&f3));
        let t2 = gpu.tensor(&[64, h4, w4]);
        self.inner1.record(gpu, list, View::chw(&c7), h4, w4, View::chw(&t2));
        let add_bilinear = Resampling {
            filter: Filter::Bilinear,
            accumulate: true,
        };
        record_resize_planes(gpu, list, Planes::of(&c10, 64, (h8, w8)), &t2, (h4, w4), add_bilinear);
        let f2 = gpu.tensor(&[h4, w4, 32]);
        self.output2.record(gpu, list, View::chw(&t2), h4, w4, View::hwc(&f2));
        let t1 = [gpu.tensor(&[32, h2, w2]), gpu.tensor(&[32, h2, w2])];
        for (half, t) in t1.iter().enumerate() {
            self.inner2[half].record(gpu, list, View::chw(&c4), h2, w2, View::chw(t));
            let planes = Planes {
                tensor: &t2,
                first: 32 * half,
                c: 32,
                hw: (h4, w4),
            };
            record_resize_planes(gpu, list, planes, t, (h2, w2), add_bilinear);
        }
        let f1 = gpu.tensor(&[h2, w2, 16]);
        let call = ConvCall {
            second: Some(&t1[1]),
            ..ConvCall::new(View::chw(&t1[0]), (h2, w2), View::hwc(&f1))
        };
        self.output3.record_call(gpu, list, call);
        FeatureMaps {
            levels: [f1, f2, f3],
            height: h,
            width: w,
        }
    }
}

/// Pastes the interior of tile `t` of one pyramid level (`win`, `[h/s, w/s, C]` of the
/// window) into the full-size level `full` (`[H/s, W/s, C]`): an interleaved map is one
/// plane `C` times as wide, so a rectangle of it is a rectangle of that plane.
fn paste_hwc(gpu: &Gpu, list: &mut CommandList, t: &Tile, win: &GpuTensor, full: &GpuTensor) {
    let (fh, fw, c) = (full.shape[0], full.shape[1], full.shape[2]);
    let s = t.src.h / win.shape[0];
    let inner = t.inner().scaled_down(s);
    let copy = RectCopy {
        src: PlaneSet::of(win, (win.shape[0], win.shape[1] * c)),
        from: Rect::new(inner.y, inner.x * c, inner.h, inner.w * c),
        dst: PlaneSet::of(full, (fh, fw * c)),
        to: (t.out.y / s, t.out.x / s * c),
        c: 1,
    };
    record_copy_rect(gpu, list, "tile", copy);
}
