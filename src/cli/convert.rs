//! `ddlmvs convert IN OUT`: a PyTorch checkpoint to safetensors, or a training
//! checkpoint of `ddlmvs train` to a model file (backbone + trained DDL head, or
//! the whole network of `train --full`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::Result;
use crate::io::checkpoint::{StateDict, normalise_state_dict};
use crate::io::safetensors_io::{load_safetensors_with_metadata, load_weights, save_safetensors};
use crate::model::Weights;
use crate::train::full_trainer::load_whole_checkpoint;
use crate::train::state::{CHECKPOINT_FORMAT, load_checkpoint};
use crate::train::trainer::model_weights;

#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// PyTorch checkpoint (`.ckpt`, zip format), safetensors file, or a training
    /// checkpoint of `ddlmvs train` (`ckpt_*.safetensors`).
    pub input: PathBuf,
    /// Output `.safetensors` file (written atomically).
    pub output: PathBuf,
    /// With a training checkpoint: the backbone it was trained on (default: the bundled
    /// PatchmatchNet weights).
    #[arg(long)]
    pub weights: Option<PathBuf>,
}

/// Whether `path` is a training checkpoint (safetensors with `format` metadata).
fn is_training_checkpoint(path: &Path) -> bool {
    load_safetensors_with_metadata(path).is_ok_and(|(_, meta)| meta.get("format").is_some_and(|f| f == CHECKPOINT_FORMAT))
}

fn export_training_checkpoint(a: &ConvertArgs) -> Result<()> {
    // the head's checkpoint, else the whole network's (`train --full`)
    let state = load_checkpoint(&a.input).or_else(|head| load_whole_checkpoint(&a.input).map_err(|_| head))?;
    let whole = state.params.contains("feature.conv0.conv.weight");
    let backbone = Weights::load_or_bundled(a.weights.as_deref())?;
    let (sd, meta) = model_weights(&backbone, state.params.into_vec(), state.step, &state.config);
    save_safetensors(&a.output, &sd, Some(&meta))?;
    println!(
        "wrote the model of training step {} ({} tensors, {} values; backbone: {}) to {}",
        state.step,
        sd.len(),
        sd.num_values(),
        if whole {
            "the checkpoint's own, trained end to end".to_string()
        } else {
            Weights::source_name(a.weights.as_deref())
        },
        a.output.display()
    );
    Ok(())
}

pub fn run(a: &ConvertArgs) -> Result<()> {
    if is_training_checkpoint(&a.input) {
        return export_training_checkpoint(a);
    }
    let sd = normalise_state_dict(load_weights(&a.input)?)?;
    let sd: StateDict = sd
        .into_vec()
        .into_iter()
        .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
        .collect();
    let mut meta = BTreeMap::new();
    meta.insert(
        "source".to_string(),
        a.input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
    );
    meta.insert("converted_by".to_string(), format!("ddlmvs {}", env!("CARGO_PKG_VERSION")));
    save_safetensors(&a.output, &sd, Some(&meta))?;
    println!("wrote {} tensors ({} values) to {}", sd.len(), sd.num_values(), a.output.display());
    Ok(())
}
