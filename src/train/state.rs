//! Training checkpoints: one safetensors file holding the head's parameters under
//! their state-dict names, the Adam moments as `adam.m.<name>` / `adam.v.<name>`,
//! and metadata with the step, the random generator's state and a free-form
//! configuration string (JSON written by the caller). Files are named
//! `ckpt_{step:08}.safetensors` in a run directory; [`latest_checkpoint`] finds the
//! one `--resume` continues from and [`prune_checkpoints`] keeps the last few.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::checkpoint::StateDict;
use crate::io::safetensors_io::{load_safetensors_with_metadata, save_safetensors};
use crate::tensor::HostTensor;
use crate::train::init::{TensorRole, head_tensors, init_head};
use crate::train::rng::Rng;

/// The `format` metadata entry of a training checkpoint.
pub const CHECKPOINT_FORMAT: &str = "ddlmvs-train-checkpoint-v1";
/// Name prefix of Adam's first moments.
pub const ADAM_M_PREFIX: &str = "adam.m.";
/// Name prefix of Adam's second moments.
pub const ADAM_V_PREFIX: &str = "adam.v.";

/// Everything a training run needs to continue exactly where it stopped.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainState {
    /// Optimizer steps taken so far (Adam's bias-correction count).
    pub step: u64,
    /// Every head tensor (learnable ones and BatchNorm running statistics) by name.
    pub params: StateDict,
    /// Adam first moments, keyed by parameter name (learnable tensors only).
    pub adam_m: StateDict,
    /// Adam second moments, keyed by parameter name (learnable tensors only).
    pub adam_v: StateDict,
    /// The training loop's random generator (crops, flips, sample order).
    pub rng: Rng,
    /// Free-form configuration (JSON), stored verbatim.
    pub config: String,
}

impl TrainState {
    /// Step 0 of a fresh run: the head initialised with PyTorch's defaults from
    /// `Rng::new(seed)` (which then continues as the run's generator), zero moments.
    pub fn fresh(seed: u64, config: impl Into<String>) -> TrainState {
        let mut rng = Rng::new(seed);
        let params = init_head(&mut rng);
        let zeros = || -> StateDict {
            head_tensors()
                .into_iter()
                .filter(|(_, _, role)| role.is_learnable())
                .map(|(n, shape, _)| (n, HostTensor::zeros(shape)))
                .collect()
        };
        TrainState {
            step: 0,
            adam_m: zeros(),
            adam_v: zeros(),
            params,
            rng,
            config: config.into(),
        }
    }
}

/// Check that the moments name parameters that exist, with the same shapes, and that
/// `m` and `v` cover the same tensors.
fn check_consistent(state: &TrainState) -> Result<()> {
    for (what, sd, other) in [("adam.m", &state.adam_m, &state.adam_v), ("adam.v", &state.adam_v, &state.adam_m)] {
        for (name, t) in sd.iter() {
            let p = state
                .params
                .get(name)
                .ok_or_else(|| Error::tensor(name, format!("has an {what} moment but is not a parameter")))?;
            if p.shape != t.shape {
                return Err(Error::tensor(
                    name,
                    format!("{what} moment has shape {:?}, the parameter {:?}", t.shape, p.shape),
                ));
            }
            if !other.contains(name) {
                return Err(Error::tensor(name, format!("has an {what} moment but not the other one")));
            }
        }
    }
    Ok(())
}

/// The rng state as metadata text: four 16-digit hex words joined by commas.
fn format_rng(rng: &Rng) -> String {
    rng.state().iter().map(|w| format!("{w:016x}")).collect::<Vec<_>>().join(",")
}

/// Parse [`format_rng`]'s text back into a generator.
fn parse_rng(text: &str) -> std::result::Result<Rng, String> {
    let words: Vec<&str> = text.split(',').collect();
    if words.len() != 4 {
        return Err(format!("rng state `{text}` should be 4 comma-separated hex words"));
    }
    let mut s = [0u64; 4];
    for (slot, w) in s.iter_mut().zip(&words) {
        *slot = u64::from_str_radix(w.trim(), 16).map_err(|_| format!("rng state word `{w}` is not a hex u64"))?;
    }
    Rng::from_state(s).map_err(|e| e.to_string())
}

/// Save `state` to `path` atomically (`<path>.tmp`, then rename). Refuses a state
/// whose Adam moments do not match its parameters.
pub fn save_checkpoint(path: &Path, state: &TrainState) -> Result<()> {
    check_consistent(state)?;
    let mut sd = StateDict::new();
    for (name, t) in state.params.iter() {
        sd.insert(name, t.clone());
    }
    for (name, t) in state.adam_m.iter() {
        sd.insert(format!("{ADAM_M_PREFIX}{name}"), t.clone());
    }
    for (name, t) in state.adam_v.iter() {
        sd.insert(format!("{ADAM_V_PREFIX}{name}"), t.clone());
    }
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), CHECKPOINT_FORMAT.to_string());
    meta.insert("step".to_string(), state.step.to_string());
    meta.insert("rng".to_string(), format_rng(&state.rng));
    meta.insert("config".to_string(), state.config.clone());
    save_safetensors(path, &sd, Some(&meta))
}

/// Load a checkpoint of the DDL head ([`head_tensors`]); see [`load_checkpoint_expecting`].
pub fn load_checkpoint(path: &Path) -> Result<TrainState> {
    load_checkpoint_expecting(path, &head_tensors())
}

/// Take tensor `name` out of `sd`, checking its shape and that every value is finite
/// (and, for second moments, not negative).
fn take_checked(path: &Path, sd: &mut StateDict, name: &str, shape: &[usize], non_negative: bool) -> Result<HostTensor> {
    let bad = |msg: String| Error::format(path, None, format!("tensor `{name}`: {msg}"));
    let t = sd.remove(name).ok_or_else(|| bad("missing from the checkpoint".into()))?;
    if t.shape != shape {
        return Err(bad(format!("has shape {:?}, expected {shape:?}", t.shape)));
    }
    if let Some((i, v)) = t.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(bad(format!("value {v} at flat index {i} is not finite")));
    }
    if non_negative && let Some((i, v)) = t.data.iter().enumerate().find(|(_, v)| **v < 0.0) {
        return Err(bad(format!("second moment {v} at flat index {i} is negative")));
    }
    Ok(t)
}

/// One metadata entry, or an error naming the file and the key.
fn meta_entry<'a>(path: &Path, meta: &'a BTreeMap<String, String>, key: &str) -> Result<&'a str> {
    meta.get(key)
        .map(String::as_str)
        .ok_or_else(|| Error::format(path, None, format!("checkpoint metadata has no `{key}` entry")))
}

/// Load and validate a checkpoint holding exactly the tensors `expected` (each with
/// its shape; learnable ones also with `adam.m.`/`adam.v.` moments): every tensor
/// present with its shape, every value finite, second moments not negative, no
/// unexpected tensor, and the `format`, `step` and `rng` metadata parse. Errors name
/// the file and the tensor or entry.
pub fn load_checkpoint_expecting(path: &Path, expected: &[(String, Vec<usize>, TensorRole)]) -> Result<TrainState> {
    let (mut sd, meta) = load_safetensors_with_metadata(path)?;
    let format = meta_entry(path, &meta, "format")?;
    if format != CHECKPOINT_FORMAT {
        return Err(Error::format(
            path,
            None,
            format!("checkpoint format `{format}`, expected `{CHECKPOINT_FORMAT}`"),
        ));
    }
    let step_text = meta_entry(path, &meta, "step")?;
    let step = step_text
        .parse::<u64>()
        .map_err(|_| Error::format(path, None, format!("checkpoint step `{step_text}` is not an unsigned integer")))?;
    let rng = parse_rng(meta_entry(path, &meta, "rng")?).map_err(|e| Error::format(path, None, format!("checkpoint metadata: {e}")))?;
    let config = meta.get("config").cloned().unwrap_or_default();

    let mut state = TrainState {
        step,
        params: StateDict::new(),
        adam_m: StateDict::new(),
        adam_v: StateDict::new(),
        rng,
        config,
    };
    for (name, shape, role) in expected {
        let p = take_checked(path, &mut sd, name, shape, false)?;
        state.params.insert(name.clone(), p);
        if role.is_learnable() {
            let m = take_checked(path, &mut sd, &format!("{ADAM_M_PREFIX}{name}"), shape, false)?;
            let v = take_checked(path, &mut sd, &format!("{ADAM_V_PREFIX}{name}"), shape, true)?;
            state.adam_m.insert(name.clone(), m);
            state.adam_v.insert(name.clone(), v);
        }
    }
    if let Some(extra) = sd.names().next() {
        return Err(Error::format(
            path,
            None,
            format!("tensor `{extra}`: not expected in this checkpoint ({} unexpected in all)", sd.len()),
        ));
    }
    Ok(state)
}

/// The checkpoint file of `step` in `dir`: `dir/ckpt_{step:08}.safetensors`.
pub fn checkpoint_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!("ckpt_{step:08}.safetensors"))
}

/// The step of a checkpoint file name (`ckpt_` + at least 8 digits + `.safetensors`).
pub fn checkpoint_step(file_name: &str) -> Option<u64> {
    let digits = file_name.strip_prefix("ckpt_")?.strip_suffix(".safetensors")?;
    if digits.len() < 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The checkpoints in `dir` as (step, path), oldest step first. Other files
/// (including `.tmp` leftovers) are ignored; a directory that does not exist has none.
pub fn list_checkpoints(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let Some(step) = name.to_str().and_then(checkpoint_step) else {
            continue;
        };
        if entry.path().is_file() {
            found.push((step, entry.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// The checkpoint with the highest step in `dir`, if any.
pub fn latest_checkpoint(dir: &Path) -> Result<Option<PathBuf>> {
    Ok(list_checkpoints(dir)?.pop().map(|(_, p)| p))
}

/// Delete all but the `keep` newest checkpoints in `dir`; returns the deleted paths.
/// `keep` must be at least 1 (deleting every checkpoint is never what a run wants).
pub fn prune_checkpoints(dir: &Path, keep: usize) -> Result<Vec<PathBuf>> {
    if keep == 0 {
        return Err(Error::Invalid(format!(
            "prune_checkpoints({}): keep must be at least 1",
            dir.display()
        )));
    }
    let all = list_checkpoints(dir)?;
    let excess = all.len().saturating_sub(keep);
    let mut removed = Vec::with_capacity(excess);
    for (_, path) in all.into_iter().take(excess) {
        std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        removed.push(path);
    }
    Ok(removed)
}
