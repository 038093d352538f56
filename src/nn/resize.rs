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

// ---- training: bilinear x2 upsampling's backward (FeatureNet's FPN) -------------------

crate::nn::fmap::uniform_blocks! {
    /// `struct P` of shaders/train/upsample2_bwd.wgsl.
    Upsample2BwdParams { n: u32, h: u32, w: u32, accumulate: u32 }
}

/// The backward of a bilinear x2 upsampling of `planes` planes of `h` x `w`:
/// `dout [planes, 2h, 2w]` in, `din [planes, h, w]` out (added to when `accumulate`).
pub struct Upsample2Bwd<'a> {
    pub dout: &'a GpuTensor,
    pub din: &'a GpuTensor,
    pub planes: usize,
    pub h: usize,
    pub w: usize,
    pub accumulate: bool,
}

/// Records shaders/train/upsample2_bwd.wgsl (a gather, fixed order).
pub fn record_upsample2_bwd(gpu: &Gpu, list: &mut CommandList, a: &Upsample2Bwd) -> crate::Result<()> {
    let n = a.planes * a.h * a.w;
    if a.din.len() != n || a.dout.len() != 4 * n || a.h < 2 || a.w < 2 {
        return Err(crate::Error::Invalid(format!(
            "record_upsample2_bwd: {} planes of {}x{} need din of {n} and dout of {} elements, have {} and {}",
            a.planes,
            a.h,
            a.w,
            4 * n,
            a.din.len(),
            a.dout.len()
        )));
    }
    let p = Upsample2BwdParams {
        n: crate::nn::fmap::word(n),
        h: crate::nn::fmap::word(a.h),
        w: crate::nn::fmap::word(a.w),
        accumulate: a.accumulate as u32,
    };
    let bindings = vec![crate::nn::fmap::uniform(gpu, &p), (&a.dout.buffer).into(), (&a.din.buffer).into()];
    list.push_kernel(gpu, KernelSpec::new(Shader::Upsample2Bwd), bindings, n, 25 * n as u64);
    Ok(())
}

/// Taps (i0, i1, weight of i1) of output `o` of a x2 bilinear upsampling of length `n`, as [`cpu_resize`].
fn up2_taps(o: usize, n: usize) -> (usize, usize, f32) {
    let c = ((o as f32 + 0.5) * 0.5 - 0.5).max(0.0);
    let i0 = c as usize;
    (i0, (i0 + 1).min(n - 1), c - i0 as f32)
}

/// [`cpu_resize`]'s bilinear x2 upsampling in any precision (for finite differences).
pub fn upsample2_t<T: crate::nn::mixture::Real>(x: &[T], planes: usize, h: usize, w: usize) -> Vec<T> {
    let (oh, ow) = (2 * h, 2 * w);
    let mut out = vec![T::of(0.0); planes * oh * ow];
    for c in 0..planes {
        let pl = &x[c * h * w..(c + 1) * h * w];
        for oy in 0..oh {
            let (y0, y1, ly) = up2_taps(oy, h);
            for ox in 0..ow {
                let (x0, x1, lx) = up2_taps(ox, w);
                let (ly, lx, one) = (T::of(ly), T::of(lx), T::of(1.0));
                let top = (one - lx) * pl[y0 * w + x0] + lx * pl[y0 * w + x1];
                let bot = (one - lx) * pl[y1 * w + x0] + lx * pl[y1 * w + x1];
                out[(c * oh + oy) * ow + ox] = (one - ly) * top + ly * bot;
            }
        }
    }
    out
}

/// CPU twin of [`record_upsample2_bwd`]: the scatter of `dout` onto `din`
/// (written, or added to when `accumulate`).
pub fn upsample2_bwd_t<T: crate::nn::mixture::Real>(dout: &[T], planes: usize, (h, w): (usize, usize), accumulate: bool, din: &mut [T]) {
    let (oh, ow) = (2 * h, 2 * w);
    let mut acc = vec![T::of(0.0); planes * h * w];
    for c in 0..planes {
        for oy in 0..oh {
            let (y0, y1, ly) = up2_taps(oy, h);
            for ox in 0..ow {
                let (x0, x1, lx) = up2_taps(ox, w);
                let g = dout[(c * oh + oy) * ow + ox];
                for (yy, wy) in [(y0, 1.0 - ly), (y1, ly)] {
                    for (xx, wx) in [(x0, 1.0 - lx), (x1, lx)] {
                        acc[(c * h + yy) * w + xx] += T::of(wy * wx) * g;
                    }
                }
            }
        }
    }
    for (d, a) in din.iter_mut().zip(acc) {
        *d = if accumulate { *d + a } else { a };
    }
}
