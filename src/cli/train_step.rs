//! `ddlmvs train-step`: one training step of the DDL head from a file, for
//! checks against the original code's tensors.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::io::safetensors_io::{load_safetensors, load_weights, save_safetensors};
use crate::train::step::{StepInputs, train_step};

#[derive(clap::Args, Debug)]
pub struct TrainStepArgs {
    /// The head's weights (safetensors or checkpoint; tensors prefixed `upsample_net.`).
    #[arg(long)]
    pub weights: PathBuf,
    /// A safetensors file with `train.input.{image, depth, depth_gt, mask}` and the depth range.
    #[arg(long)]
    pub inputs: PathBuf,
    /// Also take one Adam step (lr 1e-3) and write `adam1.<name>` for every tensor.
    #[arg(long)]
    pub adam_step: bool,
    /// Output safetensors file (written atomically).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &TrainStepArgs) -> Result<()> {
    let head: BTreeMap<_, _> = load_weights(&a.weights)?
        .into_vec()
        .into_iter()
        .map(|(k, v)| (k.strip_prefix("module.").map(str::to_string).unwrap_or(k), v))
        .filter(|(k, _)| k.starts_with("upsample_net."))
        .collect();
    if head.is_empty() {
        return Err(Error::format(
            &a.weights,
            None,
            "no `upsample_net.*` tensors: not a DDL head's weights",
        ));
    }
    let sd = load_safetensors(&a.inputs)?;
    let inputs = StepInputs::from_state_dict(&sd, &a.inputs)?;
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let t0 = std::time::Instant::now();
    let r = train_step(&gpu, &head, &inputs, a.adam_step).map_err(|e| match e {
        Error::Tensor { name, message } => Error::format(&a.weights, None, format!("tensor `{name}`: {message}")),
        e => e,
    })?;
    let t = &r.terms;
    eprintln!(
        "batch {} of {}x{}: loss {:.6} = 2 x depth {:.6} + smoothness {:.6} + edge {:.6} + bimodal {:.6} ({} valid pixels), {:.2} s",
        inputs.batch,
        inputs.w,
        inputs.h,
        t.total,
        t.depth,
        t.smooth,
        t.edge,
        t.bimodal,
        t.count,
        t0.elapsed().as_secs_f64()
    );
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), format!("ddlmvs {} train-step", env!("CARGO_PKG_VERSION")));
    save_safetensors(&a.out, &r.tensors, Some(&meta))?;
    println!("wrote {} tensors to {}", r.tensors.len(), a.out.display());
    Ok(())
}
