//! `ddlmvs convert IN OUT`: checkpoint to safetensors.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::Result;
use crate::io::checkpoint::{StateDict, normalise_state_dict};
use crate::io::safetensors_io::{load_weights, save_safetensors};

#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// PyTorch checkpoint (`.ckpt`, zip format) or safetensors file.
    pub input: PathBuf,
    /// Output `.safetensors` file (written atomically).
    pub output: PathBuf,
}

pub fn run(a: &ConvertArgs) -> Result<()> {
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
