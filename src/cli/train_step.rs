//! `ddlmvs train-step`: one training step of the DDL head (or, with `--full`,
//! of the whole network) from a file, for checks against the original code's tensors.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::io::checkpoint::StateDict;
use crate::io::safetensors_io::{load_counters, load_safetensors, load_weights, save_safetensors};
use crate::train::full_step::{FullInputs, full_step};
use crate::train::loss::LossTerms;
use crate::train::step::{StepInputs, train_step};

#[derive(clap::Args, Debug)]
pub struct TrainStepArgs {
    /// The head's weights (safetensors or checkpoint; tensors prefixed `upsample_net.`);
    /// with `--full`, the whole network's.
    #[arg(long)]
    pub weights: PathBuf,
    /// A safetensors file with `train.input.{image, depth, depth_gt, mask}` and the depth range;
    /// with `--full`, `train.input.{imgs, proj, depth_gt, mask}.stage_s` and the depth range.
    #[arg(long)]
    pub inputs: PathBuf,
    /// Train the whole network end to end: FeatureNet, the three PatchMatch stages and
    /// the head, with the depth terms of every stage and iteration.
    #[arg(long)]
    pub full: bool,
    /// Also take one Adam step (lr 1e-3) and write `adam1.<name>` for every tensor.
    #[arg(long)]
    pub adam_step: bool,
    /// Output safetensors file (written atomically).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &TrainStepArgs) -> Result<()> {
    if a.full {
        return run_full(a);
    }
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
    let r = train_step(&gpu, &head, &inputs, a.adam_step).map_err(in_weights(a))?;
    eprintln!(
        "batch {} of {}x{}: loss {:.6} = 2 x {}, {:.2} s",
        inputs.batch,
        inputs.w,
        inputs.h,
        r.terms.total,
        terms_line(&r.terms),
        t0.elapsed().as_secs_f64()
    );
    write(a, &r.tensors)
}

/// The loss's terms, as the original prints them.
fn terms_line(t: &LossTerms) -> String {
    format!(
        "depth {:.6} + smoothness {:.6} + edge {:.6} + bimodal {:.6} ({} valid pixels)",
        t.depth, t.smooth, t.edge, t.bimodal, t.count
    )
}

/// A tensor error as an error of the weights file.
fn in_weights(a: &TrainStepArgs) -> impl Fn(Error) -> Error + '_ {
    |e| match e {
        Error::Tensor { name, message } => Error::format(&a.weights, None, format!("tensor `{name}`: {message}")),
        e => e,
    }
}

fn write(a: &TrainStepArgs, tensors: &StateDict) -> Result<()> {
    let mut meta = BTreeMap::new();
    let what = if a.full { "train-step --full" } else { "train-step" };
    meta.insert("source".to_string(), format!("ddlmvs {} {what}", env!("CARGO_PKG_VERSION")));
    save_safetensors(&a.out, tensors, Some(&meta))?;
    println!("wrote {} tensors to {}", tensors.len(), a.out.display());
    Ok(())
}

/// `--full`: the whole network's step.
fn run_full(a: &TrainStepArgs) -> Result<()> {
    let mut sd = StateDict::new();
    for (k, v) in load_weights(&a.weights)?.into_vec() {
        sd.insert(k.strip_prefix("module.").map(str::to_string).unwrap_or(k), v);
    }
    if !sd.contains("feature.conv0.conv.weight") || !sd.contains("upsample_net.mlpconv0.conv.weight") {
        return Err(Error::format(
            &a.weights,
            None,
            "not a whole DDL-MVS network: `--full` needs FeatureNet (`feature.*`), the stages (`patchmatch_*`) and the head (`upsample_net.*`)",
        ));
    }
    let inputs = FullInputs::from_state_dict(&load_safetensors(&a.inputs)?, &a.inputs)?;
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let t0 = std::time::Instant::now();
    // a checkpoint's counters are dropped: its step writes no `num_batches_tracked`
    let counters = load_counters(&a.weights).unwrap_or_default();
    let r = full_step(&gpu, (&sd, &counters), &inputs, a.adam_step).map_err(in_weights(a))?;
    let (b, views, secs) = (inputs.b, inputs.views, t0.elapsed().as_secs_f64());
    let size = format!("{}x{}", inputs.w, inputs.h);
    eprintln!(
        "batch {b} of {size}, {views} views: whole loss {:.4} = 2 x {}, {secs:.1} s",
        r.terms.total,
        terms_line(&r.terms)
    );
    write(a, &r.tensors)
}
