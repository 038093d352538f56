//! Network layers. Each layer holds its (BatchNorm-folded) parameters, a plain
//! Rust CPU version used as the reference in tests, and a GPU version that
//! records dispatches of a WGSL kernel into a `CommandList`.

pub mod batchnorm;
pub mod conv;
pub mod conv_dilated;
pub mod conv_train;
pub mod conv_tune;
pub mod featurenet_train;
pub mod fmap;
pub mod mixture;
pub mod mlp;
pub mod mlp_train;
pub mod patchmatch_ops;
pub mod patchmatch_train;
pub mod rect;
pub mod reduce;
pub mod resize;

pub use conv::{Conv2d, ConvCall, ConvKind, ConvShape, ConvTiling, GpuConv, Layout, Shaped};
pub use mlp::Mlp;
