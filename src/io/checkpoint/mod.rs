//! PyTorch zip checkpoints (`torch.save`, format ≥ 1.6) read without executing anything.
//!
//! The archive holds `<prefix>/data.pkl` (a pickle), `<prefix>/data/<key>` (one raw
//! little-endian blob per tensor storage) and `<prefix>/version`. The pickle is run by a
//! small interpreter that knows only the opcodes such files use and only a handful of
//! globals (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
//! `torch._utils._rebuild_parameter` and the `torch.*Storage` types); anything else is
//! refused with an error naming it. Every size is checked before anything is allocated,
//! and objects live in a flat arena, so hostile input can neither recurse nor balloon.

mod archive;
mod build;
mod pickle;

use std::collections::HashMap;
use std::path::Path;

use archive::Archive;
use build::{Builder, find_state_dict};
use pickle::Machine;

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

// ---------------------------------------------------------------------------------------
// State dict

/// An ordered map from tensor name to float32 tensor (the order of the file).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StateDict {
    entries: Vec<(String, HostTensor)>,
    index: HashMap<String, usize>,
}

impl StateDict {
    pub fn new() -> Self {
        Self::default()
    }
    /// Insert or replace (a replaced entry keeps its position). Returns the old tensor.
    pub fn insert(&mut self, name: impl Into<String>, t: HostTensor) -> Option<HostTensor> {
        let name = name.into();
        if let Some(&i) = self.index.get(&name) {
            return Some(std::mem::replace(&mut self.entries[i].1, t));
        }
        self.index.insert(name.clone(), self.entries.len());
        self.entries.push((name, t));
        None
    }
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
    /// Remove an entry (O(n): positions of later entries shift).
    pub fn remove(&mut self, name: &str) -> Option<HostTensor> {
        let i = self.index.remove(name)?;
        let (_, t) = self.entries.remove(i);
        for (j, (n, _)) in self.entries.iter().enumerate().skip(i) {
            self.index.insert(n.clone(), j);
        }
        Some(t)
    }
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn iter(&self) -> impl Iterator<Item = (&str, &HostTensor)> {
        self.entries.iter().map(|(n, t)| (n.as_str(), t))
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(n, _)| n.as_str())
    }
    pub fn into_vec(self) -> Vec<(String, HostTensor)> {
        self.entries
    }
    /// Total number of float values in all tensors.
    pub fn num_values(&self) -> usize {
        self.entries.iter().map(|(_, t)| t.data.len()).sum()
    }
}

impl FromIterator<(String, HostTensor)> for StateDict {
    fn from_iter<I: IntoIterator<Item = (String, HostTensor)>>(iter: I) -> Self {
        let mut sd = StateDict::new();
        for (n, t) in iter {
            sd.insert(n, t);
        }
        sd
    }
}

/// Strip the `module.` prefix that `DataParallel` adds. Fails if stripping makes two names collide.
pub fn normalise_state_dict(sd: StateDict) -> Result<StateDict> {
    let mut out = StateDict::new();
    for (name, t) in sd.into_vec() {
        let stripped = name.strip_prefix("module.").map(str::to_owned).unwrap_or(name);
        if out.contains(&stripped) {
            return Err(Error::tensor(stripped, "appears both with and without the `module.` prefix"));
        }
        out.insert(stripped, t);
    }
    Ok(out)
}
// ---------------------------------------------------------------------------------------
// Limits

/// Largest `data.pkl` accepted (real ones are well under 1 MiB).
const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Total float values materialised from one checkpoint (1 GiB of f32).
const MAX_TOTAL_VALUES: usize = 1 << 28;

/// Little-endian floating-point element formats of tensor files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum FloatFormat {
    F32,
    F64,
    F16,
    BF16,
}

/// Decodes little-endian elements of `format` to f32 (a trailing partial
/// element is ignored; callers check sizes).
pub(crate) fn decode_le_floats(bytes: &[u8], format: FloatFormat) -> Vec<f32> {
    match format {
        FloatFormat::F32 => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        FloatFormat::F64 => bytes
            .chunks_exact(8)
            .map(|b| {
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                f64::from_le_bytes(a) as f32
            })
            .collect(),
        FloatFormat::F16 => bytes
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        FloatFormat::BF16 => bytes
            .chunks_exact(2)
            .map(|b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16))
            .collect(),
    }
}

/// Load the float tensors of a PyTorch zip checkpoint, in file order.
///
/// Uses the `model` (or `state_dict`) entry of the top-level dict if present, otherwise the
/// top-level dict itself when it is a state dict. Float32 tensors are returned as they are,
/// float64/float16/bfloat16 converted to float32; integer tensors (BatchNorm
/// `num_batches_tracked`) are dropped. Names are returned unchanged (see
/// [`normalise_state_dict`] for the `module.` prefix).
pub fn load_torch_checkpoint(path: &Path) -> Result<StateDict> {
    let mut archive = Archive::open(path)?;
    let pkl_name = archive.pickle_name()?;
    let prefix = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_owned();
    archive.check_byte_order(&prefix)?;

    let code = archive.read(&pkl_name, MAX_PICKLE_BYTES)?;
    let mut m = Machine::new(&code);
    let top = m
        .run()
        .map_err(|e| archive.error(format!("{pkl_name} at byte {}: {e}", m.op_pos)))?;
    let builder = Builder::new(&mut archive, &prefix, &pkl_name);
    let sd_dict = find_state_dict(&m, &top).map_err(|msg| builder.fail(msg))?;
    builder.build(&m, sd_dict)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_conversion() {
        let f16_to_f32 = |h: u16| half::f16::from_bits(h).to_f32();
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7e00).is_nan());
    }

    #[test]
    fn normalise_strips_prefix_and_detects_collisions() {
        let t = HostTensor::zeros(vec![1]);
        let sd: StateDict = [("module.a".to_string(), t.clone()), ("b".to_string(), t.clone())]
            .into_iter()
            .collect();
        let n = normalise_state_dict(sd).unwrap();
        assert_eq!(n.names().collect::<Vec<_>>(), vec!["a", "b"]);
        let sd: StateDict = [("module.a".to_string(), t.clone()), ("a".to_string(), t)].into_iter().collect();
        assert!(normalise_state_dict(sd).is_err());
    }
}
