//! Resizing planes: bilinear (align_corners=False) and nearest, on the GPU and CPU.

use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    Bilinear,
    Nearest,
}

/// `c` planes of `h` x `w` of a tensor, from plane `first` on.
#[derive(Clone, Copy)]
pub struct Planes<'a> {
    pub tensor: &'a GpuTensor,
    pub first: usize,
    pub c: usize,
    pub hw: (usize, usize),
}

impl<'a> Planes<'a> {
    /// The first `c` planes of `tensor`.
    pub fn of(tensor: &'a GpuTensor, c: usize, hw: (usize, usize)) -> Self {
        Planes { tensor, first: 0, c, hw }
    }
}

/// How planes are resized: the filter, and whether the result is added to
/// the output instead of written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Resampling {
    pub filter: Filter,
    pub accumulate: bool,
}

impl Resampling {
    /// `filter`, written over the output.
    pub fn write(filter: Filter) -> Self {
        Resampling { filter, accumulate: false }
    }
}

/// Records `output (+)= resize(input)` to `out_hw` (`input.c` planes).
pub fn record_resize_planes(gpu: &Gpu, list: &mut CommandList, input: Planes, output: &GpuTensor, out_hw: (usize, usize), how: Resampling) {
    let ((ih, iw), (oh, ow), c) = (input.hw, out_hw, input.c);
    let spec = KernelSpec::new(Shader::Resize)
        .u("IN_OFF", input.first * ih * iw)
        .u("C", c)
        .u("IH", ih)
        .u("IW", iw)
        .u("OH", oh)
        .u("OW", ow)
        .b("BILINEAR", how.filter == Filter::Bilinear)
        .b("ACCUMULATE", how.accumulate);
    list.push_kernel(
        gpu,
        spec,
        vec![(&input.tensor.buffer).into(), (&output.buffer).into()],
        c * oh * ow,
        0,
    );
}

/// Nearest-neighbour upsampling of a `[.., H, W]` tensor to twice the size,
/// into a fresh `[.., 2H, 2W]` tensor.
pub fn upsample_nearest_x2(gpu: &Gpu, list: &mut CommandList, input: &GpuTensor) -> GpuTensor {
    let n = input.shape.len();
    assert!(n >= 2, "upsample_nearest_x2: shape {:?} has no plane", input.shape);
    let (h, w) = (input.shape[n - 2], input.shape[n - 1]);
    let c = input.shape[..n - 2].iter().product();
    let mut shape = input.shape.clone();
    shape[n - 2] = 2 * h;
    shape[n - 1] = 2 * w;
    let out = gpu.tensor(&shape);
    let how = Resampling::write(Filter::Nearest);
    record_resize_planes(gpu, list, Planes::of(input, c, (h, w)), &out, (2 * h, 2 * w), how);
    out
}

/// CPU reference of the resize kernel.
pub fn cpu_resize(x: &[f32], c: usize, (ih, iw): (usize, usize), (oh, ow): (usize, usize), filter: Filter) -> Vec<f32> {
    let mut out = vec![0f32; c * oh * ow];
    let (ry, rx) = (ih as f32 / oh as f32, iw as f32 / ow as f32);
    for ch in 0..c {
        let plane = &x[ch * ih * iw..(ch + 1) * ih * iw];
        for oy in 0..oh {
            for ox in 0..ow {
                let v = match filter {
                    Filter::Bilinear => {
                        let sy = ((oy as f32 + 0.5) * ry - 0.5).max(0.0);
                        let sx = ((ox as f32 + 0.5) * rx - 0.5).max(0.0);
                        let (y0, x0) = (sy as usize, sx as usize);
                        let (y1, x1) = ((y0 + 1).min(ih - 1), (x0 + 1).min(iw - 1));
                        let (ly, lx) = (sy - y0 as f32, sx - x0 as f32);
                        let top = (1.0 - lx) * plane[y0 * iw + x0] + lx * plane[y0 * iw + x1];
                        let bot = (1.0 - lx) * plane[y1 * iw + x0] + lx * plane[y1 * iw + x1];
                        (1.0 - ly) * top + ly * bot
                    }
                    Filter::Nearest => {
                        let sy = ((oy as f32 * ry).floor() as usize).min(ih - 1);
                        let sx = ((ox as f32 * rx).floor() as usize).min(iw - 1);
                        plane[sy * iw + sx]
                    }
                };
                out[(ch * oh + oy) * ow + ox] = v;
            }
        }
    }
    out
}
