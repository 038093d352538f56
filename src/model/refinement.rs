//! PatchmatchNet's residual depth refinement (SPEC 4, 4.1) and the shared
//! front end that DDL-MVS's head also starts with.

use crate::error::Result;
use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};
use crate::model::head_layers::FRONT_END;
use crate::model::weights::Weights;
use crate::nn::conv::{ConvCall, View};
use crate::nn::{ConvKind, GpuConv};

/// conv0 (image), conv1, conv2 (depth), deconv + bn (depth, up to full size).
pub struct RefinementFront {
    conv0: GpuConv,
    conv1: GpuConv,
    conv2: GpuConv,
    deconv: GpuConv,
}

/// The front end's result: the two halves of the concatenation the heads read,
/// `concat(deconv branch, image branch)` = 16 channels at full size, kept as two
/// buffers so that each stays within the binding limit at large sizes; and
/// the normalised half-size depth.
pub struct FrontOutputs {
    /// Deconvolution branch, `[8, H, W]` (channels 0..8 of the concatenation).
    pub up: GpuTensor,
    /// Image branch, `[8, H, W]` (channels 8..16).
    pub image: GpuTensor,
    pub depth_norm: GpuTensor,
}

impl RefinementFront {
    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        let [conv0, conv1, conv2, deconv] = FRONT_END else {
            unreachable!("the front end is conv0, conv1, conv2, deconv")
        };
        Ok(RefinementFront {
            conv0: conv0.load(w)?.to_gpu(gpu),
            conv1: conv1.load(w)?.to_gpu(gpu),
            conv2: conv2.load(w)?.to_gpu(gpu),
            deconv: deconv.load(w)?.to_gpu(gpu),
        })
    }

    /// `image` [3, H, W], `depth` [H/2, W/2]; `range` is a uniform (dmin, dmax - dmin).
    pub fn record(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        image: &GpuTensor,
        depth: &GpuTensor,
        range: &std::sync::Arc<crate::gpu::GpuBuffer>,
    ) -> FrontOutputs {
        let (h, w) = (image.shape[1], image.shape[2]);
        let (h2, w2) = (h / 2, w / 2);
        let depth_norm = gpu.tensor(&[h2, w2]);
        list.push_shaped(
            gpu,
            "refine",
            KernelSpec::new(Shader::Affine).u("N", h2 * w2),
            vec![range.into(), (&depth.buffer).into(), (&depth_norm.buffer).into()],
            h2 * w2,
            0,
        );
        let image_branch = gpu.tensor(&[8, h, w]);
        self.conv0.record(gpu, list, View::chw(image), h, w, View::chw(&image_branch));
        let c1 = gpu.tensor(&[8, h2, w2]);
        self.conv1.record(gpu, list, View::chw(&depth_norm), h2, w2, View::chw(&c1));
        let c2 = gpu.tensor(&[8, h2, w2]);
        self.conv2.record(gpu, list, View::chw(&c1), h2, w2, View::chw(&c2));
        let up = gpu.tensor(&[8, h, w]);
        self.deconv.record(gpu, list, View::chw(&c2), h2, w2, View::chw(&up));
        FrontOutputs {
            up,
            image: image_branch,
            depth_norm,
        }
    }
}

/// The residual tail: conv3 (16 -> 8) and res (8 -> 1).
pub struct ResidualHead {
    conv3: GpuConv,
    res: GpuConv,
}

impl ResidualHead {
    pub fn load(w: &Weights, gpu: &Gpu) -> Result<Self> {
        Ok(ResidualHead {
            conv3: w.conv_bn_relu("upsample_net.conv3", 16, 8, 3, 1)?.to_gpu(gpu),
            res: w
                .conv(
                    "upsample_net.res",
                    8,
                    1,
                    ConvKind::Conv {
                        k: 3,
                        stride: 1,
                        pad: 1,
                        dil: 1,
                    },
                    false,
                )?
                .to_gpu(gpu),
        })
    }

    /// Refined full-size depth `D0 = (up2(Dn) + r) R + dmin`.
    pub fn record(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        front: &FrontOutputs,
        range: &std::sync::Arc<crate::gpu::GpuBuffer>,
    ) -> GpuTensor {
        let (h, w) = (front.up.shape[1], front.up.shape[2]);
        let c3 = gpu.tensor(&[8, h, w]);
        let call = ConvCall {
            second: Some(&front.image),
            ..ConvCall::new(View::chw(&front.up), (h, w), View::chw(&c3))
        };
        self.conv3.record_call(gpu, list, call);
        let r = gpu.tensor(&[1, h, w]);
        self.res.record(gpu, list, View::chw(&c3), h, w, View::chw(&r));
        let out = gpu.tensor(&[h, w]);
        list.push_shaped(
            gpu,
            "refine",
            KernelSpec::new(Shader::RefineOutput).plane(h, w),
            vec![
                range.into(),
                (&front.depth_norm.buffer).into(),
                (&r.buffer).into(),
                (&out.buffer).into(),
            ],
            h * w,
            0,
        );
        out
    }
}
