//! The state-dict builder: finds the state dict in the unpickled objects and turns its
//! tensor references into float32 [`HostTensor`]s (storage decoding, bounds checks,
//! strided gathering), reading each storage from the archive once.

use std::collections::HashMap;
use std::rc::Rc;

use super::archive::Archive;
use super::pickle::{DType, Dict, Key, Machine, Obj, TensorRef, Value};
use super::{FloatFormat, MAX_TOTAL_VALUES, StateDict, decode_le_floats};
use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// The dict of `m` that `v` refers to, if it is one.
fn dict_of<'m>(m: &'m Machine, v: &Value) -> Option<&'m Dict> {
    match m.object(v) {
        Some(Obj::Dict(d)) => Some(d),
        _ => None,
    }
}

/// The tensor of `m` that `v` refers to, if it is one.
fn tensor_of<'m>(m: &'m Machine, v: &Value) -> Option<&'m TensorRef> {
    match m.object(v) {
        Some(Obj::Tensor(t)) => Some(t),
        _ => None,
    }
}

/// The state dict inside the top-level object: its `model` (or `state_dict`) entry if
/// present, otherwise the top-level dict itself when all its values are tensors.
pub(super) fn find_state_dict<'m>(m: &'m Machine, top: &Value) -> std::result::Result<&'m Dict, String> {
    let top_dict = dict_of(m, top).ok_or_else(|| format!("top-level object is a {}, expected a dict", m.kind(top)))?;
    for want in ["model", "state_dict"] {
        if let Some(&i) = top_dict.index.get(&Key::Str(Rc::from(want))) {
            let v = &top_dict.items[i].1;
            return dict_of(m, v).ok_or_else(|| format!("top-level `{want}` entry is a {}, expected a dict", m.kind(v)));
        }
    }
    if !top_dict.items.is_empty() && top_dict.items.iter().all(|(_, v)| tensor_of(m, v).is_some()) {
        return Ok(top_dict);
    }
    let keys: Vec<String> = top_dict
        .items
        .iter()
        .take(8)
        .map(|(k, _)| match k {
            Value::Str(s) => format!("`{}`", s.chars().take(40).collect::<String>()),
            other => m.kind(other).to_string(),
        })
        .collect();
    Err(format!(
        "no `model` entry and the top-level dict is not a state dict (keys: {})",
        keys.join(", ")
    ))
}

/// Builds the [`StateDict`] tensor by tensor, decoding each storage once.
pub(super) struct Builder<'a, 'p> {
    archive: &'a mut Archive<'p>,
    /// The archive's directory prefix (`<name>/`), where `data/<key>` entries live.
    prefix: &'a str,
    /// The pickle's name, which prefixes every error message.
    pkl_name: &'a str,
    cache: HashMap<Rc<str>, (DType, Rc<Decoded>)>,
    /// Float values materialised so far.
    total: usize,
    out: StateDict,
}

impl<'a, 'p> Builder<'a, 'p> {
    pub(super) fn new(archive: &'a mut Archive<'p>, prefix: &'a str, pkl_name: &'a str) -> Self {
        Builder {
            archive,
            prefix,
            pkl_name,
            cache: HashMap::new(),
            total: 0,
            out: StateDict::new(),
        }
    }

    pub(super) fn fail(&self, msg: String) -> Error {
        self.archive.error(format!("{}: {msg}", self.pkl_name))
    }

    /// Adds every tensor of `sd_dict` (integer tensors are dropped) and returns the result.
    pub(super) fn build(mut self, m: &Machine, sd_dict: &Dict) -> Result<StateDict> {
        for (k, v) in &sd_dict.items {
            let Value::Str(name) = k else {
                return Err(self.fail(format!("state dict key is a {}, not a str", m.kind(k))));
            };
            let name: &str = name;
            let t = tensor_of(m, v).ok_or_else(|| self.fail(format!("state dict entry `{name}` is a {}, not a tensor", m.kind(v))))?;
            self.add(name, t)?;
        }
        Ok(self.out)
    }

    /// Adds the tensor `t` as `name` (nothing if it is an integer tensor).
    fn add(&mut self, name: &str, t: &TensorRef) -> Result<()> {
        let numel = check_tensor(t, name).map_err(|e| self.fail(e.to_string()))?;
        let st = &t.storage;
        let decoded = self.storage(t)?;
        let Decoded::Float(data) = &*decoded else {
            return Ok(()); // integer tensors (num_batches_tracked) are not needed
        };
        if data.len() != st.numel {
            return Err(self.fail(format!(
                "storage `{}` is declared with {} elements in one place and {} in another",
                st.key,
                data.len(),
                st.numel
            )));
        }
        self.count_values(name, numel)?;
        let values = gather(data, t, numel);
        if self.out.contains(name) {
            return Err(self.fail(format!("tensor `{name}` appears twice")));
        }
        self.out.insert(
            name,
            HostTensor {
                shape: t.size.clone(),
                data: values,
            },
        );
        Ok(())
    }

    /// The decoded storage of `t`, read from the archive on first use.
    fn storage(&mut self, t: &TensorRef) -> Result<Rc<Decoded>> {
        let st = &t.storage;
        if let Some((dt, d)) = self.cache.get(&st.key) {
            if *dt != st.dtype {
                return Err(self.fail(format!(
                    "storage `{}` is used as both {} and {}",
                    st.key,
                    dt.name(),
                    st.dtype.name()
                )));
            }
            return Ok(d.clone());
        }
        let entry = format!("{}data/{}", self.prefix, st.key);
        let want = (st.numel * st.dtype.size()) as u64;
        let bytes = self.archive.read(&entry, want)?;
        if bytes.len() as u64 != want {
            return Err(self.fail(format!(
                "storage `{entry}` has {} bytes, but {} {} elements need {want}",
                bytes.len(),
                st.numel,
                st.dtype.name()
            )));
        }
        let d = Rc::new(if st.dtype.is_float() {
            decode_storage(&bytes, st.dtype)
        } else {
            Decoded::Int
        });
        self.cache.insert(st.key.clone(), (st.dtype, d.clone()));
        Ok(d)
    }

    /// Counts `numel` more values against the checkpoint's limits.
    fn count_values(&mut self, name: &str, numel: usize) -> Result<()> {
        self.total = self.total.saturating_add(numel);
        let total = self.total;
        if total > MAX_TOTAL_VALUES {
            return Err(self.fail(format!("checkpoint holds more than {MAX_TOTAL_VALUES} values")));
        }
        // Each value is stored in the file (in 2 bytes at least) unless views overlap or
        // share a storage: allow one value per byte of the file (a few views of one
        // storage, tied weights) and no more, so a few bytes cannot make gigabytes.
        let len = self.archive.len();
        if total as u64 > len {
            return Err(self.fail(format!(
                "tensor `{name}`: the tensors so far have {total} values, more than a {len}-byte file can hold \
                 (views overlapping their storage?)"
            )));
        }
        Ok(())
    }
}

/// Decoded storage: float data, or a marker for integer storages (never decoded).
enum Decoded {
    Float(Vec<f32>),
    Int,
}

fn decode_storage(bytes: &[u8], dtype: DType) -> Decoded {
    let format = match dtype {
        DType::F32 => FloatFormat::F32,
        DType::F64 => FloatFormat::F64,
        DType::F16 => FloatFormat::F16,
        DType::BF16 => FloatFormat::BF16,
        DType::I64 | DType::I32 => return Decoded::Int,
    };
    Decoded::Float(decode_le_floats(bytes, format))
}

/// Gather `t`'s elements from `data` honouring offset and strides (bounds already checked).
fn gather(data: &[f32], t: &TensorRef, numel: usize) -> Vec<f32> {
    let nd = t.size.len();
    // Contiguous row-major?
    let mut contiguous = true;
    let mut expect = 1usize;
    for d in (0..nd).rev() {
        if t.size[d] != 1 && t.stride[d] != expect {
            contiguous = false;
        }
        expect = expect.saturating_mul(t.size[d]);
    }
    if contiguous {
        return data[t.offset..t.offset + numel].to_vec();
    }
    let mut out = Vec::with_capacity(numel);
    let mut idx = vec![0usize; nd];
    for _ in 0..numel {
        let mut off = t.offset;
        for (i, st) in idx.iter().zip(&t.stride) {
            off += i * st;
        }
        out.push(data[off]);
        for d in (0..nd).rev() {
            idx[d] += 1;
            if idx[d] < t.size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

/// Number of elements of `t` and a bounds check against its storage.
fn check_tensor(t: &TensorRef, name: &str) -> Result<usize> {
    let numel = t
        .size
        .iter()
        .try_fold(1usize, |a, &s| a.checked_mul(s))
        .filter(|&n| n <= MAX_TOTAL_VALUES)
        .ok_or_else(|| Error::tensor(name, format!("size {:?} is too large", t.size)))?;
    if numel == 0 {
        return Ok(0);
    }
    let mut last = t.offset;
    for (&s, &st) in t.size.iter().zip(&t.stride) {
        last = (s - 1)
            .checked_mul(st)
            .and_then(|x| last.checked_add(x))
            .ok_or_else(|| Error::tensor(name, "stride overflow"))?;
    }
    if last >= t.storage.numel {
        return Err(Error::tensor(
            name,
            format!(
                "size {:?}, stride {:?}, offset {} reach element {last} of a storage with {} elements",
                t.size, t.stride, t.offset, t.storage.numel
            ),
        ));
    }
    Ok(numel)
}

#[cfg(test)]
mod tests {
    use super::super::pickle::StorageRef;
    use super::*;

    #[test]
    fn strided_gather_and_bounds() {
        let st = StorageRef {
            dtype: DType::F32,
            key: Rc::from("0"),
            numel: 6,
        };
        let data: Vec<f32> = (0..6).map(|x| x as f32).collect();
        // transpose of a 2x3 row-major matrix
        let t = TensorRef {
            storage: st.clone(),
            offset: 0,
            size: vec![3, 2],
            stride: vec![1, 3],
        };
        let n = check_tensor(&t, "t").unwrap();
        assert_eq!(gather(&data, &t, n), vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        let t = TensorRef {
            storage: st.clone(),
            offset: 2,
            size: vec![2],
            stride: vec![2],
        };
        assert_eq!(gather(&data, &t, 2), vec![2.0, 4.0]);
        let bad = TensorRef {
            storage: st.clone(),
            offset: 3,
            size: vec![2, 2],
            stride: vec![2, 1],
        };
        let e = check_tensor(&bad, "bad").unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("bad") && e.contains("storage with 6"));
        let huge = TensorRef {
            storage: st,
            offset: 0,
            size: vec![usize::MAX, 2],
            stride: vec![0, 0],
        };
        assert!(check_tensor(&huge, "huge").is_err());
    }
}
