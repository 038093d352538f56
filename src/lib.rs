//! ddlmvs: learned multi-view stereo (PatchmatchNet / DDL-MVS) on wgpu.

pub mod cli;
pub mod engine;
pub mod error;
pub mod fusion;
pub mod gpu;
pub mod nn;
pub mod io;
pub mod model;
pub mod tensor;
pub mod train;
pub mod synth;
pub mod eval;

pub use error::{Error, Result};
pub use tensor::HostTensor;
