//! Device probes: arithmetic properties of the adapter that decide whether
//! results can match PyTorch's CPU kernels bit for bit.

use crate::error::{Error, Result};
use crate::gpu::Shader;

use super::{CommandList, Gpu, KernelSpec};

/// How the device evaluates WGSL's `fma(a, b, c)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FmaRounding {
    /// One rounding, as a hardware FMA (and as oneDNN's CPU kernels).
    Fused,
    /// A rounded multiply, then a rounded add (lavapipe).
    Unfused,
}

/// Runs `fma(1 + 2^-12, 1 + 2^-12, -(1 + 2^-11))` on the device: 2^-24 when
/// fused, 0 when the product is rounded first.
pub fn fma_rounding(gpu: &Gpu) -> Result<FmaRounding> {
    let a = 1.0f32 + 2f32.powi(-12);
    let c = -(1.0f32 + 2f32.powi(-11));
    let values = gpu.upload(&[4], &[a, a, c, f32::NAN]);
    let mut list = CommandList::new();
    list.push("probe", KernelSpec::new(Shader::FmaProbe), vec![(&values.buffer).into()], 1, 0);
    gpu.run(&list)?;
    let r = gpu.read(&values)?[3];
    if r == a.mul_add(a, c) {
        Ok(FmaRounding::Fused)
    } else if r == a * a + c {
        Ok(FmaRounding::Unfused)
    } else {
        Err(Error::Gpu(format!(
            "fma probe returned {r:e}, neither the fused (2^-24) nor the unfused (0) result"
        )))
    }
}
