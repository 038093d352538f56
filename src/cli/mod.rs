//! The `ddlmvs` command line: one module per subcommand.

pub mod convert;
pub mod devices;
pub mod eval;
pub mod fuse;
pub mod fuse_merge;
pub mod import_colmap;
pub mod infer;
pub mod precompile;
pub mod pseudo_gt;
pub mod run;
pub mod synth;
pub mod train;
pub mod train_step;
pub mod tune;

use clap::{Parser, Subcommand};

use crate::error::Result;

#[derive(Parser, Debug)]
#[command(
    name = "ddlmvs",
    version,
    about = "Learned multi-view stereo (PatchmatchNet, DDL-MVS) on any GPU through wgpu"
)]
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
    /// Fuse depth maps into a coloured point cloud (PLY) and per-view masks.
    Fuse(fuse::FuseArgs),
    /// Write a COLMAP workspace (images/, sparse/) in the MVSNet layout (images/, cams/, pair.txt).
    ImportColmap(import_colmap::ImportColmapArgs),
    /// `infer` on every view, then `fuse` into OUT/fused.ply.
    Run(run::RunArgs),
    /// Render a procedural multi-view scene with exact depth ground truth (MVSNet layout).
    Synth(synth::SynthArgs),
    /// Evaluate depth maps (depth_est/) against a scene's depth_gt/ and mask/.
    Eval(eval::EvalArgs),
    /// A training scene from photographs without ground truth: the depths several views agree on.
    PseudoGt(pseudo_gt::PseudoGtArgs),
    /// Train the DDL head on scenes with ground truth (the backbone stays frozen).
    Train(train::TrainArgs),
    /// One training step of the DDL head from a file (loss, outputs, every gradient; optionally one Adam step).
    TrainStep(train_step::TrainStepArgs),
    /// Compile the kernels of inference and training up front (fills the driver's shader cache).
    Precompile(precompile::PrecompileArgs),
    /// Time the convolution variants of every layer on this device and remember the fastest.
    Tune(tune::TuneArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Infer(a) => infer::run(&a),
        Command::Convert(a) => convert::run(&a),
        Command::Devices(a) => devices::run(&a),
        Command::Fuse(a) => fuse::run(&a),
        Command::ImportColmap(a) => import_colmap::run(&a),
        Command::Run(a) => run::run(&a),
        Command::Tune(a) => tune::run(&a),
        Command::Precompile(a) => precompile::run(&a),
        Command::Synth(a) => synth::run(&a),
        Command::Eval(a) => eval::run(&a),
        Command::PseudoGt(a) => pseudo_gt::run(&a),
        Command::Train(a) => train::run(&a),
        Command::TrainStep(a) => train_step::run(&a),
    }
}
