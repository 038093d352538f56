//! `ddlmvs run`: `infer` on every view with its defaults, then `fuse` into
//! `OUT/fused.ply` (masks in `OUT/mask/`), PatchmatchNet's output layout.

use std::path::PathBuf;

use crate::engine::{Engine, EngineConfig};
use crate::error::Result;
use crate::fusion::FusionParams;

use super::fuse::{FuseThresholds, fuse_to_file};
use super::infer::{open_scene, plan_views, run_plan};
use crate::model::Weights;

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Scene folder: the MVSNet layout (images/, cams/, pair.txt) or a COLMAP workspace (images/, sparse/).
    pub scene: PathBuf,
    /// Weights: PatchmatchNet `.ckpt` or its safetensors conversion
    /// (default: the bundled PatchmatchNet weights, params_000007, compiled into the binary).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder: depth_est/, confidence/, preview/, mask/, fused.ply.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub thresholds: FuseThresholds,
}

pub fn run(a: &RunArgs) -> Result<()> {
    let scene = open_scene(&a.scene)?;
    let plan = plan_views(&scene, None, 4)?;
    let weights = Weights::load_or_bundled(a.weights.as_deref())?;
    let engine = Engine::new(&weights, EngineConfig::default())?;
    eprintln!(
        "device: {}; weights: {}",
        engine.gpu.adapter_name,
        Weights::source_name(a.weights.as_deref())
    );
    eprintln!("{}", run_plan(&engine, &scene, &plan, None, &a.out, false)?);
    let ply = a.out.join("fused.ply");
    let params: FusionParams = a.thresholds.into();
    let s = fuse_to_file(engine.gpu.clone(), &scene, &a.out, &ply, params, None, false, false)?;
    eprintln!("{s}; wrote {}", ply.display());
    Ok(())
}
