//! ddlmvs: learned multi-view stereo (PatchmatchNet / DDL-MVS) on wgpu.

pub mod cli;
pub mod engine;
pub mod error;
pub mod eval;
pub mod fusion;
pub mod gpu;
pub mod hash;
pub mod io;
pub mod model;
pub mod nn;
pub mod plot;
pub mod synth;
pub mod tensor;
pub mod train;

pub use error::{Error, Result};
pub use tensor::HostTensor;
