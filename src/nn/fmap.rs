//! Training-side tensor handles. Training kernels take their shapes at run
//! time (a small uniform block at binding 0, see [`Params`]), so one compiled
//! pipeline serves every layer shape and crop size, and they read parameters
//! from storage buffers that the optimizer writes.
//!
//! Feature maps are batched and planar: item `b`, channel `c`, row `y`,
//! column `x` of an [`Fmap`] is element
//! `offset + b * bstride + (c * h + y) * w + x` of its buffer. A channel
//! concatenation is one buffer whose channel ranges are separate views
//! ([`Fmap::channels`]); nothing is copied to concatenate.

use std::sync::Arc;

use crate::gpu::buffer::Binding;
use crate::gpu::{Gpu, GpuBuffer, GpuTensor};

/// A batched planar feature map `[B, C, H, W]` inside a buffer.
#[derive(Clone)]
pub struct Fmap {
    pub buf: Arc<GpuBuffer>,
    /// Element offset of item 0, channel 0.
    pub offset: usize,
    /// Elements from one batch item to the next.
    pub bstride: usize,
    pub b: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

impl Fmap {
    /// Panics, naming the map as `what`, unless it is `[b, c, h, w]`.
    pub fn expect_shape(&self, what: &str, (b, c, h, w): (usize, usize, usize, usize)) {
        let got = [self.b, self.c, self.h, self.w];
        assert!(got == [b, c, h, w], "{what}: expected a [{b}, {c}, {h}, {w}] map, got {got:?}");
    }

    /// A fresh, densely packed map (contents unspecified: pooled buffers are reused).
    pub fn new(gpu: &Gpu, b: usize, c: usize, h: usize, w: usize) -> Fmap {
        let n = b * c * h * w;
        Fmap {
            buf: gpu.buffer(n.max(1) as u64 * 4),
            offset: 0,
            bstride: c * h * w,
            b,
            c,
            h,
            w,
        }
    }

    /// A densely packed map holding `data` (`[B, C, H, W]` row-major).
    pub fn upload(gpu: &Gpu, b: usize, c: usize, h: usize, w: usize, data: &[f32]) -> Fmap {
        assert_eq!(data.len(), b * c * h * w, "upload: data does not match [{b}, {c}, {h}, {w}]");
        let f = Fmap::new(gpu, b, c, h, w);
        gpu.queue.write_buffer(f.buf.raw(), 0, bytemuck::cast_slice(data));
        f
    }

    /// Wraps a dense tensor whose last three dimensions are `[C, H, W]`
    /// (an optional leading batch axis).
    pub fn from_tensor(t: &GpuTensor) -> Fmap {
        let s = &t.shape;
        let (b, c, h, w) = match s.len() {
            2 => (1, 1, s[0], s[1]),
            3 => (1, s[0], s[1], s[2]),
            4 => (s[0], s[1], s[2], s[3]),
            _ => panic!("Fmap::from_tensor: shape {s:?} is not [C, H, W] or [B, C, H, W]"),
        };
        Fmap {
            buf: t.buffer.clone(),
            offset: 0,
            bstride: c * h * w,
            b,
            c,
            h,
            w,
        }
    }

    /// The view of channels `range` (same batch stride).
    pub fn channels(&self, range: std::ops::Range<usize>) -> Fmap {
        assert!(range.end <= self.c, "channel range {range:?} outside {} channels", self.c);
        Fmap {
            offset: self.offset + range.start * self.h * self.w,
            c: range.len(),
            ..self.clone()
        }
    }

    /// Elements of one plane.
    pub fn plane(&self) -> usize {
        self.h * self.w
    }

    /// Elements the view covers (`B * C * H * W`).
    pub fn len(&self) -> usize {
        self.b * self.c * self.h * self.w
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// True when the view is one dense `[B, C, H, W]` block.
    pub fn is_dense(&self) -> bool {
        self.bstride == self.c * self.h * self.w || self.b == 1
    }

    pub fn binding(&self) -> Binding {
        (&self.buf).into()
    }

    /// The view's elements, densely packed `[B, C, H, W]` (waits for the device).
    pub fn read(&self, gpu: &Gpu) -> crate::Result<Vec<f32>> {
        let per = self.c * self.h * self.w;
        if self.is_dense() {
            return gpu.read_range(&self.buf, self.offset, self.len());
        }
        let mut out = Vec::with_capacity(self.len());
        for b in 0..self.b {
            out.extend(gpu.read_range(&self.buf, self.offset + b * self.bstride, per)?);
        }
        Ok(out)
    }
}

/// A dense `[B, C, H, W]` map on the host (what the CPU twins read).
#[derive(Clone, Copy)]
pub struct HostMap<'a> {
    pub data: &'a [f32],
    pub b: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

/// A range of a flat parameter (or gradient, or moment) buffer: every
/// learnable tensor of a model lives in one storage buffer at an element offset.
#[derive(Clone)]
pub struct ParamSlice {
    pub buf: Arc<GpuBuffer>,
    pub offset: usize,
    pub len: usize,
}

impl ParamSlice {
    /// Elements `[offset, offset + len)` of `buf`.
    pub fn new(buf: Arc<GpuBuffer>, offset: usize, len: usize) -> Self {
        ParamSlice { buf, offset, len }
    }
    pub fn binding(&self) -> Binding {
        (&self.buf).into()
    }
    /// The sub-range `[start, start + len)` of this slice.
    pub fn sub(&self, start: usize, len: usize) -> ParamSlice {
        assert!(start + len <= self.len, "parameter sub-range outside its slice");
        ParamSlice {
            buf: self.buf.clone(),
            offset: self.offset + start,
            len,
        }
    }
}

/// A `usize` as a 32-bit kernel parameter (panics past `u32::MAX`).
pub fn word(v: usize) -> u32 {
    u32::try_from(v).expect("kernel parameter exceeds u32")
}

/// Declares kernel parameter blocks, one `Name { field: type, ... }` each:
/// `#[repr(C)]` plain-old-data structs of public fields in the order of the
/// WGSL `struct P` they mirror (sizes checked in `tests/shaders_validate.rs`),
/// for [`uniform`].
macro_rules! uniform_blocks {
    ($($(#[$doc:meta])* $name:ident { $($field:ident: $ty:ty),+ $(,)? })+) => {
        $(
            $(#[$doc])*
            #[repr(C)]
            #[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
            pub struct $name {
                $(pub $field: $ty),+
            }
        )+
    };
}
pub(crate) use uniform_blocks;

/// A typed parameter block, the `#[repr(C)]` twin of a kernel's WGSL
/// `struct P` (checked in `tests/shaders_validate.rs`), as the uniform at binding 0.
pub fn uniform<T: bytemuck::Pod>(gpu: &Gpu, block: &T) -> Binding {
    (&gpu.uniform(bytemuck::bytes_of(block))).into()
}

/// A view's element offset and batch stride, two words of a parameter block.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ViewWords {
    pub off: u32,
    pub bstride: u32,
}

impl ViewWords {
    pub fn of(f: &Fmap) -> Self {
        ViewWords {
            off: word(f.offset),
            bstride: word(f.bstride),
        }
    }
}

/// The run-time parameter block of a training kernel: 32-bit words (u32, or
/// f32 by bit pattern), bound as a uniform at binding 0. The WGSL side
/// declares a struct of the same fields in the same order; kernels read it
/// once at the top of `main`, before any branch or loop (lavapipe loads
/// uniforms lane by lane inside masked code).
#[derive(Clone, Debug, Default)]
pub struct Params(pub Vec<u32>);

impl Params {
    pub fn new() -> Self {
        Params(Vec::new())
    }
    pub fn u(mut self, v: usize) -> Self {
        self.0.push(u32::try_from(v).expect("kernel parameter exceeds u32"));
        self
    }
    pub fn f(mut self, v: f32) -> Self {
        self.0.push(v.to_bits());
        self
    }
    /// The block as a uniform buffer (padded to 16 bytes).
    pub fn upload(&self, gpu: &Gpu) -> Binding {
        let words = if self.0.is_empty() { vec![0u32; 4] } else { self.0.clone() };
        (&gpu.uniform(bytemuck::cast_slice(&words))).into()
    }
}
