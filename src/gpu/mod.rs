//! GPU runtime: device set-up, buffers, the kernel registry and the recorded
//! command list. Nothing above this layer touches wgpu directly except to hand
//! in a host-owned device.

pub mod buffer;
pub mod command;
pub mod compile;
pub mod context;
pub mod peak;
pub mod pipeline_cache;
pub mod preprocess;
pub mod probe;
pub mod registry;
pub mod unroll;

pub use buffer::{Binding, GpuBuffer, GpuTensor};
pub use command::{CommandList, Dispatch};
pub use compile::CompileStats;
pub use context::Gpu;
pub use registry::{ConstValue, KernelSpec, Shader};
