//! A recorded list of kernel dispatches, kept apart from wgpu so that model
//! code builds plain data and the context decides how to encode and submit it.

use super::buffer::Binding;
use super::registry::KernelSpec;

/// Invocations per workgroup of every kernel (1-D).
pub const WORKGROUP: u32 = 64;
const MAX_GROUPS: u32 = 65535;

#[derive(Clone)]
pub struct Dispatch {
    pub kernel: KernelSpec,
    pub bindings: Vec<Binding>,
    pub groups: [u32; 3],
    /// Stage name for timing and error messages.
    pub label: &'static str,
    /// Multiply-accumulates done, for GFLOP/s reports.
    pub macs: u64,
}

#[derive(Default, Clone)]
pub struct CommandList {
    pub dispatches: Vec<Dispatch>,
}

/// Workgroup counts covering `invocations` threads of a 1-D kernel; large
/// counts fold into y. Shaders rebuild the linear index with `linear_id`.
pub fn groups_for(invocations: usize) -> [u32; 3] {
    let wg = (invocations as u64).div_ceil(WORKGROUP as u64).max(1);
    if wg <= MAX_GROUPS as u64 {
        [wg as u32, 1, 1]
    } else {
        let y = wg.div_ceil(MAX_GROUPS as u64);
        [MAX_GROUPS, y as u32, 1]
    }
}

impl CommandList {
    pub fn new() -> Self {
        Self::default()
    }
    /// Records a kernel over `invocations` threads.
    pub fn push(&mut self, label: &'static str, kernel: KernelSpec, bindings: Vec<Binding>, invocations: usize, macs: u64) {
        self.dispatches.push(Dispatch {
            kernel,
            bindings,
            groups: groups_for(invocations),
            label,
            macs,
        });
    }
    pub fn append(&mut self, other: CommandList) {
        self.dispatches.extend(other.dispatches);
    }
    pub fn is_empty(&self) -> bool {
        self.dispatches.is_empty()
    }
    /// Largest single buffer bound by any dispatch, in bytes.
    pub fn max_binding_bytes(&self) -> u64 {
        self.dispatches
            .iter()
            .flat_map(|d| d.bindings.iter())
            .map(|b| b.size.unwrap_or(b.buffer.size - b.offset))
            .max()
            .unwrap_or(0)
    }
    /// Bytes of the distinct buffers the list touches.
    pub fn distinct_bytes(&self) -> u64 {
        let mut seen = std::collections::HashMap::new();
        for b in self.dispatches.iter().flat_map(|d| d.bindings.iter()) {
            seen.insert(b.buffer.id, b.buffer.size);
        }
        seen.values().sum()
    }
    pub fn total_macs(&self) -> u64 {
        self.dispatches.iter().map(|d| d.macs).sum()
    }
}
