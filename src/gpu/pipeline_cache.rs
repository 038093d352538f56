//! wgpu's pipeline cache (a Vulkan `VkPipelineCache`) kept in a file per
//! adapter, so that drivers which compile at pipeline creation skip the
//! compile on later runs. The file wraps the driver's blob in a small header
//! with a checksum: a truncated or corrupt file is ignored (one warning on
//! stderr), never handed to the driver, never an error.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, Once};

/// Overrides the cache folder.
pub const CACHE_DIR_ENV: &str = "DDLMVS_CACHE_DIR";

const MAGIC: &[u8; 8] = b"DDLPC001";
const HEADER: usize = 16;

static WARNED: Once = Once::new();
static LAST_WARNING: Mutex<Option<String>> = Mutex::new(None);

/// Prints `msg` on stderr the first time any cache problem occurs in this process.
fn warn_once(msg: &str) {
    *LAST_WARNING.lock().unwrap() = Some(msg.to_string());
    WARNED.call_once(|| eprintln!("warning: pipeline cache: {msg} (continuing without it)"));
}

/// The latest cache problem met in this process (printed or not), if any.
pub fn last_warning() -> Option<String> {
    LAST_WARNING.lock().unwrap().clone()
}

/// The default cache folder: `$DDLMVS_CACHE_DIR`, else `$XDG_CACHE_HOME/ddlmvs`,
/// else `~/.cache/ddlmvs`; `None` when none of them is set.
pub fn default_cache_dir() -> Option<PathBuf> {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    var(CACHE_DIR_ENV)
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("ddlmvs")))
        .or_else(|| var("HOME").map(|d| d.join(".cache").join("ddlmvs")))
}

/// The cache file name for an adapter: wgpu's key (vendor, device) plus the
/// driver, its version and the wgpu major version, as file-name-safe text.
/// `None` for backends without pipeline caches.
pub fn cache_file_name(info: &wgpu::AdapterInfo) -> Option<String> {
    let key = wgpu::util::pipeline_cache_key(info)?;
    let raw = format!("{key}_{}_{}_wgpu30", info.driver, info.driver_info);
    Some(format!("{}.bin", file_safe(&raw)))
}

/// `text` as a file name: every character but ASCII letters, digits, `-` and
/// `.` replaced by `_` (for the per-adapter cache files).
pub fn file_safe(text: &str) -> String {
    text.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// FNV-1a, 64 bit: enough to catch truncation and bit rot.
fn checksum(data: &[u8]) -> u64 {
    crate::hash::fnv1a(data, crate::hash::FNV_OFFSET)
}

/// The driver blob inside a cache file, or why the file is unusable.
pub fn unwrap_blob(bytes: &[u8]) -> Result<&[u8], String> {
    if bytes.len() < HEADER || &bytes[..8] != MAGIC {
        return Err("not a ddlmvs pipeline cache file".into());
    }
    let want = u64::from_le_bytes(bytes[8..16].try_into().unwrap());
    let blob = &bytes[HEADER..];
    if checksum(blob) != want {
        return Err("checksum mismatch (truncated or corrupt)".into());
    }
    Ok(blob)
}

fn wrap_blob(blob: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + blob.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&checksum(blob).to_le_bytes());
    out.extend_from_slice(blob);
    out
}

/// A pipeline cache bound to its file.
pub struct DiskCache {
    pub cache: wgpu::PipelineCache,
    pub path: PathBuf,
    dirty: AtomicBool,
}

impl DiskCache {
    /// Opens (or starts) the cache of `info`'s adapter under `dir`. `None`
    /// when the device lacks `PIPELINE_CACHE` or the backend has no key.
    pub fn open(device: &wgpu::Device, info: &wgpu::AdapterInfo, dir: &Path) -> Option<DiskCache> {
        if !device.features().contains(wgpu::Features::PIPELINE_CACHE) {
            return None;
        }
        let path = dir.join(cache_file_name(info)?);
        let bytes = match std::fs::read(&path) {
            Ok(b) => Some(b),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => {
                warn_once(&format!("cannot read {}: {e}", path.display()));
                None
            }
        };
        let blob = bytes.as_deref().and_then(|b| match unwrap_blob(b) {
            Ok(blob) => Some(blob),
            Err(why) => {
                warn_once(&format!("ignoring {}: {why}", path.display()));
                None
            }
        });
        // SAFETY: `blob` passed our checksum, so it is bytes an earlier
        // `get_data` of an adapter with this cache key returned; with
        // `fallback`, data the driver rejects yields an empty cache.
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("ddlmvs"),
                data: blob,
                fallback: true,
            })
        };
        Some(DiskCache {
            cache,
            path,
            dirty: AtomicBool::new(false),
        })
    }

    /// Notes that new pipelines went through the cache.
    pub fn mark_dirty(&self) {
        self.dirty.store(true, Ordering::Relaxed);
    }

    /// Writes the cache back (temporary file, then rename) if pipelines were
    /// added since the last write. Failures warn once and are otherwise ignored.
    pub fn save(&self) {
        if !self.dirty.swap(false, Ordering::Relaxed) {
            return;
        }
        let Some(blob) = self.cache.get_data() else { return };
        if let Err(e) = crate::io::atomic::write_atomic_creating_dir(&self.path, &wrap_blob(&blob)) {
            warn_once(&format!("cannot write {}: {e}", self.path.display()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrapped_blob_round_trips_and_corruption_is_caught() {
        let w = wrap_blob(b"driver bytes");
        assert_eq!(unwrap_blob(&w).unwrap(), b"driver bytes");
        let mut bad = w.clone();
        *bad.last_mut().unwrap() ^= 1;
        assert!(unwrap_blob(&bad).is_err());
        assert!(unwrap_blob(&w[..w.len() - 1]).is_err());
        assert!(unwrap_blob(b"garbage").is_err());
    }
}
