//! Resizing planes: bilinear (align_corners=False) and nearest, on the GPU and CPU.

use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    Bilinear,
    Nearest,
}

/// Records `out (+)= resize(input)` for `c` planes.
#[allow(clippy::too_many_arguments)]
pub fn record_resize(
    gpu: &Gpu,
    list: &mut CommandList,
    input: &GpuTensor,
    c: usize,
    (ih, iw): (usize, usize),
    output: &GpuTensor,
    (oh, ow): (usize, usize),
    filter: Filter,
    accumulate: bool,
) {
    record_resize_from(gpu, list, input, 0, c, (ih, iw), output, (oh, ow), filter, accumulate)
}

/// As [`record_resize`], reading `c` planes of `input` from plane `first_plane` on.
#[allow(clippy::too_many_arguments)]
pub fn record_resize_from(
    gpu: &Gpu,
    list: &mut CommandList,
    input: &GpuTensor,
    first_plane: usize,
    c: usize,
    (ih, iw): (usize, usize),
    output: &GpuTensor,
    (oh, ow): (usize, usize),
    filter: Filter,
    accumulate: bool,
) {
    let spec = KernelSpec::new(Shader::Resize)
        .u("IN_OFF", first_plane * ih * iw)
        .u("C", c)
        .u("IH", ih)
        .u("IW", iw)
        .u("OH", oh)
        .u("OW", ow)
        .b("BILINEAR", filter == Filter::Bilinear)
        .b("ACCUMULATE", accumulate);
    list.push_shaped(
        gpu,
        "resize",
        spec,
        vec![(&input.buffer).into(), (&output.buffer).into()],
        c * oh * ow,
        0,
    );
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
