//! The `ddlmvs` command line: one module per subcommand.

pub mod convert;
pub mod devices;
pub mod infer;

use clap::{Parser, Subcommand};

use crate::error::Result;

#[derive(Parser, Debug)]
#[command(name = "ddlmvs", version, about = "Learned multi-view stereo (PatchmatchNet, DDL-MVS) on any GPU through wgpu")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Depth and confidence maps for the views of a scene.
    Infer(infer::InferArgs),
    /// Convert a PyTorch checkpoint to safetensors (BatchNorm kept unfolded, `module.` stripped).
    Convert(convert::ConvertArgs),
    /// List the GPU adapters and the one the engine would use.
    Devices(devices::DevicesArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Infer(a) => infer::run(&a),
        Command::Convert(a) => convert::run(&a),
        Command::Devices(a) => devices::run(&a),
    }
}
