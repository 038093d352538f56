//! The convolution tuner: which [`ConvTiling`] a layer shape runs with on
//! the device at hand.

use super::conv::{Conv2d, ConvTiling};
use crate::gpu::Gpu;

/// The tiling for `layer` on an `h` x `w` input.
pub fn tiling_for(gpu: &Gpu, layer: &Conv2d, _h: usize, _w: usize) -> ConvTiling {
    let mut t = ConvTiling::default_for(gpu, layer.cout);
    if layer.kind == super::ConvKind::Transposed {
        t.px = 2;
    }
    t
}
