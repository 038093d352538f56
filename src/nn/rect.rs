//! Rectangles of planes: crops of a full-size map (a tile with its halo) and
//! pastes of a tile's interior back into one, on the GPU and the CPU.

use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};

/// A rectangle of a plane, in pixels: rows `y..y + h`, columns `x..x + w`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    pub y: usize,
    pub x: usize,
    pub h: usize,
    pub w: usize,
}

impl Rect {
    pub fn new(y: usize, x: usize, h: usize, w: usize) -> Self {
        Rect { y, x, h, w }
    }

    pub fn area(&self) -> usize {
        self.h * self.w
    }

    /// Whether `other` lies inside this rectangle.
    pub fn contains(&self, other: &Rect) -> bool {
        other.y >= self.y && other.x >= self.x && other.y + other.h <= self.y + self.h && other.x + other.w <= self.x + self.w
    }

    /// The rectangle with every coordinate divided by `s` (exact for aligned rectangles).
    pub fn scaled_down(&self, s: usize) -> Rect {
        Rect::new(self.y / s, self.x / s, self.h / s, self.w / s)
    }
}

/// `c` planes of size `hw` of a tensor, from element `offset` on.
#[derive(Clone, Copy)]
pub struct PlaneSet<'a> {
    pub tensor: &'a GpuTensor,
    pub offset: usize,
    pub hw: (usize, usize),
}

impl<'a> PlaneSet<'a> {
    /// The tensor's planes of size `hw` from its first element.
    pub fn of(tensor: &'a GpuTensor, hw: (usize, usize)) -> Self {
        PlaneSet { tensor, offset: 0, hw }
    }
}

/// One copy: rectangle `from` of the source planes to the destination planes at `to`
/// (top-left corner, row and column), `c` planes.
#[derive(Clone, Copy)]
pub struct RectCopy<'a> {
    pub src: PlaneSet<'a>,
    pub from: Rect,
    pub dst: PlaneSet<'a>,
    pub to: (usize, usize),
    pub c: usize,
}

impl RectCopy<'_> {
    /// Whether both rectangles lie inside their planes and buffers.
    fn fits(&self) -> bool {
        let (sh, sw) = self.src.hw;
        let (dh, dw) = self.dst.hw;
        let dst_rect = Rect::new(self.to.0, self.to.1, self.from.h, self.from.w);
        Rect::new(0, 0, sh, sw).contains(&self.from)
            && Rect::new(0, 0, dh, dw).contains(&dst_rect)
            && self.src.offset + self.c * sh * sw <= self.src.tensor.len()
            && self.dst.offset + self.c * dh * dw <= self.dst.tensor.len()
    }
}

/// Records the copy `r` (`copy_rect` kernel). Panics when a rectangle leaves its planes.
pub fn record_copy_rect(gpu: &Gpu, list: &mut CommandList, label: &'static str, r: RectCopy) {
    assert!(
        r.fits(),
        "copy_rect: {:?} of {:?} to {:?} of {:?} leaves its planes",
        r.from,
        r.src.hw,
        r.to,
        r.dst.hw
    );
    let spec = KernelSpec::new(Shader::CopyRect)
        .u("C", r.c)
        .u("RH", r.from.h)
        .u("RW", r.from.w)
        .u("SW", r.src.hw.1)
        .u("SHW", r.src.hw.0 * r.src.hw.1)
        .u("SY", r.from.y)
        .u("SX", r.from.x)
        .u("DW", r.dst.hw.1)
        .u("DHW", r.dst.hw.0 * r.dst.hw.1)
        .u("DY", r.to.0)
        .u("DX", r.to.1)
        .u("SRC_OFF", r.src.offset)
        .u("DST_OFF", r.dst.offset);
    let bindings = vec![(&r.src.tensor.buffer).into(), (&r.dst.tensor.buffer).into()];
    list.push_shaped(gpu, label, spec, bindings, r.c * r.from.area(), 0);
}

/// A fresh `[c, from.h, from.w]` tensor holding rectangle `from` of `c` planes of `src`.
pub fn record_crop(gpu: &Gpu, list: &mut CommandList, label: &'static str, src: PlaneSet, c: usize, from: Rect) -> GpuTensor {
    let out = gpu.tensor(&[c, from.h, from.w]);
    let copy = RectCopy {
        src,
        from,
        dst: PlaneSet::of(&out, (from.h, from.w)),
        to: (0, 0),
        c,
    };
    record_copy_rect(gpu, list, label, copy);
    out
}

/// CPU twin of the `copy_rect` kernel on planar host data: `src` holds planes of
/// `src_hw`, `dst` planes of `dst_hw`.
pub fn copy_rect_cpu(
    src: &[f32],
    src_hw: (usize, usize),
    from: Rect,
    dst: &mut [f32],
    dst_hw: (usize, usize),
    to: (usize, usize),
    c: usize,
) {
    for ch in 0..c {
        for y in 0..from.h {
            let s = ch * src_hw.0 * src_hw.1 + (from.y + y) * src_hw.1 + from.x;
            let d = ch * dst_hw.0 * dst_hw.1 + (to.0 + y) * dst_hw.1 + to.1;
            dst[d..d + from.w].copy_from_slice(&src[s..s + from.w]);
        }
    }
}
