//! `ddlmvs run`: `infer` on every view with its defaults, then `fuse` into
//! `OUT/fused.ply` (masks in `OUT/mask/`), PatchmatchNet's output layout, and a
//! picture of the cloud, `OUT/fused_preview.png`.

use std::path::PathBuf;

use crate::engine::{Engine, EngineConfig};
use crate::error::Result;
use crate::fusion::FusionParams;

use super::fuse::{FuseOptions, FuseThresholds, MergeArgs, fuse_to_file};
use super::infer::{open_scene, plan_views, run_plan};
use crate::model::Weights;

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Scene folder: the MVSNet layout (images/, cams/, pair.txt), a COLMAP workspace (images/, sparse/) or a transforms.json folder; missing depth ranges and pairs are derived.
    pub scene: PathBuf,
    /// Weights: a PatchmatchNet or DDL-MVS `.ckpt` or its safetensors conversion (default:
    /// the bundled PatchmatchNet weights; with `--head ddl`, the bundled trained DDL-MVS weights).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Refinement head (default: from the tensor names; without --weights, PatchmatchNet's).
    #[arg(long, value_parser = ["patchmatchnet", "ddl"])]
    pub head: Option<String>,
    /// Output folder: depth_est/, confidence/, preview/, mask/, fused.ply, fused_preview.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Device memory a view may hold, as `infer --max-gpu-memory` (e.g. `2G`).
    #[arg(long, value_parser = super::infer::parse_mebibytes)]
    pub max_gpu_memory: Option<u64>,
    #[command(flatten)]
    pub thresholds: FuseThresholds,
    #[command(flatten)]
    pub merge: MergeArgs,
}

pub fn run(a: &RunArgs) -> Result<()> {
    let scene = open_scene(&a.scene)?;
    let plan = plan_views(&scene, None, 4)?;
    let head = a.head.as_deref().map(str::parse).transpose()?;
    let weights = Weights::load_for_head(a.weights.as_deref(), head)?;
    let mut config = EngineConfig {
        head,
        ..Default::default()
    };
    config.network.tiling.max_gpu_bytes = a.max_gpu_memory;
    let engine = Engine::new(&weights, config)?;
    eprintln!(
        "device: {}; weights: {}; head: {}",
        engine.gpu.adapter_name,
        Weights::source_name_for_head(a.weights.as_deref(), head),
        engine.head().name()
    );
    eprintln!("{}", run_plan(&engine, &scene, &plan, None, &a.out, false)?);
    let ply = a.out.join("fused.ply");
    let params: FusionParams = a.thresholds.into();
    let opts = FuseOptions {
        progress: true,
        merge: a.merge,
        ..Default::default()
    };
    let (s, cloud) = fuse_to_file(engine.gpu.clone(), &scene, &a.out, &ply, params, opts)?;
    eprint!("{}", s.filter_report(&params));
    eprintln!("{s}; wrote {}", ply.display());
    let preview = a.out.join("fused_preview.png");
    super::fuse::write_preview(&scene, &a.out, &cloud, 25.0, &preview)?;
    eprintln!("picture of the cloud: {}", preview.display());
    Ok(())
}
