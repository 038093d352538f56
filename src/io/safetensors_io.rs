//! safetensors weight files, and format detection between them and torch checkpoints.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;
use crate::io::checkpoint::{FloatFormat, StateDict, decode_le_floats, load_torch_checkpoint};
use crate::tensor::HostTensor;

/// Load a safetensors file. Float32 tensors are kept, float64/float16/bfloat16 converted
/// to float32, integer and boolean tensors dropped; other dtypes are an error.
/// Tensors come in the order of their data offsets (the file's order).
pub fn load_safetensors(path: &Path) -> Result<StateDict> {
    Ok(load_safetensors_with_metadata(path)?.0)
}

/// Like [`load_safetensors`], also returning the `__metadata__` string map.
pub fn load_safetensors_with_metadata(path: &Path) -> Result<(StateDict, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_safetensors(&bytes, path)
}

/// Parse safetensors bytes; `path` is only used in error messages.
pub fn parse_safetensors(bytes: &[u8], path: &Path) -> Result<(StateDict, BTreeMap<String, String>)> {
    let bad = |e: safetensors::SafeTensorError| Error::format(path, None, format!("not a valid safetensors file: {e}"));
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(bad)?;
    let st = SafeTensors::deserialize(bytes).map_err(bad)?;
    let metadata: BTreeMap<String, String> = meta
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    let mut named: Vec<(String, TensorView<'_>)> = st.tensors();
    named.sort_by_key(|(n, _)| meta.info(n).map(|i| i.data_offsets).unwrap_or((usize::MAX, usize::MAX)));
    let mut out = StateDict::new();
    for (name, view) in named {
        let shape = view.shape().to_vec();
        let d = view.data();
        let format = match view.dtype() {
            Dtype::F32 => FloatFormat::F32,
            Dtype::F64 => FloatFormat::F64,
            Dtype::F16 => FloatFormat::F16,
            Dtype::BF16 => FloatFormat::BF16,
            Dtype::BOOL | Dtype::U8 | Dtype::I8 | Dtype::I16 | Dtype::U16 | Dtype::I32 | Dtype::U32 | Dtype::I64 | Dtype::U64 => {
                continue;
            }
            other => {
                return Err(Error::format(
                    path,
                    None,
                    format!("tensor `{name}` has unsupported dtype {other:?}"),
                ));
            }
        };
        let data = decode_le_floats(d, format);
        if shape.iter().product::<usize>() != data.len() {
            return Err(Error::format(
                path,
                None,
                format!("tensor `{name}`: shape {shape:?} does not match its data"),
            ));
        }
        out.insert(name, HostTensor { shape, data });
    }
    Ok((out, metadata))
}

/// The one-value integer tensors of a safetensors file (BatchNorm's
/// `num_batches_tracked` counters, which [`load_safetensors`] drops), by name.
pub fn load_counters(path: &Path) -> Result<BTreeMap<String, i64>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_counters(&bytes, path)
}

/// [`load_counters`] of safetensors bytes; `path` is only used in error messages.
pub fn parse_counters(bytes: &[u8], path: &Path) -> Result<BTreeMap<String, i64>> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::format(path, None, format!("not a valid safetensors file: {e}")))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let d = view.data();
        let v = match (view.dtype(), d.len()) {
            (Dtype::I64, 8) => i64::from_le_bytes(d.try_into().expect("8 bytes")),
            (Dtype::I32, 4) => i32::from_le_bytes(d.try_into().expect("4 bytes")) as i64,
            _ => continue,
        };
        out.insert(name, v);
    }
    Ok(out)
}

/// Serialise a state dict (float32) with optional string metadata to safetensors bytes.
pub fn encode_safetensors(sd: &StateDict, metadata: Option<&BTreeMap<String, String>>) -> Result<Vec<u8>> {
    let bufs: Vec<(String, Vec<usize>, Vec<u8>)> = sd
        .iter()
        .map(|(n, t)| {
            (
                n.to_string(),
                t.shape.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        })
        .collect();
    let mut views = Vec::with_capacity(bufs.len());
    for (n, shape, bytes) in &bufs {
        let v =
            TensorView::new(Dtype::F32, shape.clone(), bytes).map_err(|e| Error::tensor(n.clone(), format!("cannot serialise: {e}")))?;
        views.push((n.clone(), v));
    }
    let bytes = safetensors::serialize(views, None::<HashMap<String, String>>)
        .map_err(|e| Error::Invalid(format!("safetensors serialisation failed: {e}")))?;
    Ok(match metadata {
        Some(m) if !m.is_empty() => with_metadata(bytes, m),
        _ => bytes,
    })
}

/// A JSON string literal of `s`.
fn json_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Puts `metadata` into a serialised file's header, entries in key order (the
/// safetensors crate writes them from a hash map, in a different order each run), so
/// that the same tensors and metadata always give the same bytes. Data offsets are
/// relative to the end of the header, so only the header changes.
fn with_metadata(bytes: Vec<u8>, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n])
        .expect("the crate writes UTF-8 JSON")
        .trim_end();
    let entries: Vec<String> = metadata
        .iter()
        .map(|(k, v)| format!("{}:{}", json_string(k), json_string(v)))
        .collect();
    let mut h = format!("{{\"__metadata__\":{{{}}}", entries.join(","));
    match header.strip_prefix('{').map(str::trim_start) {
        Some(rest) if rest != "}" => {
            h.push(',');
            h.push_str(rest);
        }
        _ => h.push('}'),
    }
    while h.len() % 8 != 0 {
        h.push(' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Write a state dict as safetensors, atomically (`<path>.tmp` then rename).
pub fn save_safetensors(path: &Path, sd: &StateDict, metadata: Option<&BTreeMap<String, String>>) -> Result<()> {
    let bytes = encode_safetensors(sd, metadata).map_err(|e| Error::format(path, None, e.to_string()))?;
    write_atomic(path, &bytes)
}

/// The weight-file formats [`load_weights`] understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightFormat {
    TorchZip,
    Safetensors,
}

/// Identify a weight file by its first bytes (not its extension).
pub fn sniff_weight_format(path: &Path) -> Result<WeightFormat> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut head = [0u8; 9];
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(Error::io(path, e)),
        }
    }
    let head = &head[..n];
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return Ok(WeightFormat::TorchZip);
    }
    if n == 9 {
        let hlen = u64::from_le_bytes(head[..8].try_into().unwrap_or([0; 8]));
        if head[8] == b'{' {
            if hlen.checked_add(8).is_some_and(|e| e <= len) {
                return Ok(WeightFormat::Safetensors);
            }
            return Err(Error::format(
                path,
                None,
                format!("safetensors header claims {hlen} bytes but the file has only {len}: truncated?"),
            ));
        }
    }
    if head.first() == Some(&0x80) {
        return Err(Error::format(
            path,
            None,
            "looks like a legacy (pre-1.6, non-zip) torch file; re-save it with torch.save in a recent PyTorch",
        ));
    }
    if n == 0 {
        return Err(Error::format(path, None, "empty file: not a weight file"));
    }
    Err(Error::format(
        path,
        None,
        format!(
            "neither a PyTorch zip checkpoint nor a safetensors file (starts with {:02x?})",
            head
        ),
    ))
}

/// Load weights from a torch zip checkpoint or a safetensors file, chosen by content.
/// Names are returned as stored (use `normalise_state_dict` to strip `module.`).
pub fn load_weights(path: &Path) -> Result<StateDict> {
    match sniff_weight_format(path)? {
        WeightFormat::TorchZip => load_torch_checkpoint(path),
        WeightFormat::Safetensors => load_safetensors(path),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_in_memory_and_dtype_handling() {
        let mut sd = StateDict::new();
        sd.insert("b", HostTensor::new(vec![2, 2], vec![1.0, -2.0, 3.5, f32::MIN_POSITIVE]));
        sd.insert("a", HostTensor::new(vec![], vec![7.0]));
        let mut meta = BTreeMap::new();
        meta.insert("k".to_string(), "v".to_string());
        let bytes = encode_safetensors(&sd, Some(&meta)).unwrap();
        let (back, m) = parse_safetensors(&bytes, Path::new("x.safetensors")).unwrap();
        assert_eq!(back.get("b"), sd.get("b"));
        assert_eq!(back.get("a"), sd.get("a"));
        assert_eq!(m.get("k").map(String::as_str), Some("v"));

        // f64 converted, i64 dropped
        let f64b: Vec<u8> = [1.5f64, -0.25].iter().flat_map(|v| v.to_le_bytes()).collect();
        let i64b: Vec<u8> = 5i64.to_le_bytes().to_vec();
        let views = vec![
            ("d", TensorView::new(Dtype::F64, vec![2], &f64b).unwrap()),
            ("n", TensorView::new(Dtype::I64, vec![], &i64b).unwrap()),
        ];
        let bytes = safetensors::serialize(views, None).unwrap();
        let (back, _) = parse_safetensors(&bytes, Path::new("y.safetensors")).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(back.get("d").unwrap().data, vec![1.5, -0.25]);
        // ... and read as a counter
        let counters = parse_counters(&bytes, Path::new("y.safetensors")).unwrap();
        println!("counters: {counters:?}");
        assert_eq!(counters.into_iter().collect::<Vec<_>>(), vec![("n".to_string(), 5)]);

        let e = parse_safetensors(&bytes[..bytes.len() - 3], Path::new("z.safetensors"))
            .unwrap_err()
            .to_string();
        println!("{e}");
        assert!(e.contains("z.safetensors"));
    }
}
