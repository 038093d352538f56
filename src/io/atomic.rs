//! Atomic file writes, the one helper the whole crate uses (maps, clouds,
//! checkpoints, the shader cache, the tuner's table): write
//! `<path>.tmp<pid>.<n>` in the same directory, flush it, then rename it over
//! `path`, so a reader never sees a half-written file, and processes or
//! threads writing the same file at once (tests share the caches) never write
//! into one temporary file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Error, Result};

/// A temporary name for writing `path`, unique to this process and call:
/// the same name with `.tmp<pid>.<n>` appended.
pub fn temp_path_for(path: &Path) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let mut name = path.as_os_str().to_os_string();
    name.push(format!(".tmp{}.{n}", std::process::id()));
    PathBuf::from(name)
}

/// Write `bytes` to `path` atomically (temp file in the same directory + rename).
/// On failure the temp file is removed and the original `path` is left untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_path_for(path);
    let result = (|| -> Result<()> {
        let mut f = fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
        drop(f);
        fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// [`write_atomic`] after creating `path`'s folder if it is missing (the
/// caches under the user's cache directory).
pub fn write_atomic_creating_dir(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    write_atomic(path, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = std::env::temp_dir().join(format!("ddlmvs_atomic_{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.bin");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"second");
        let leftovers = fs::read_dir(&dir)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name() != "x.bin")
            .count();
        assert_eq!(leftovers, 0, "a temporary file was left behind");
        // A directory that does not exist: error names the temp path, nothing panics.
        let bad = dir.join("no_such_dir").join("y.bin");
        let err = write_atomic(&bad, b"z").unwrap_err().to_string();
        println!("error for missing dir: {err}");
        assert!(err.contains("y.bin.tmp"), "{err}");
        let _ = fs::remove_dir_all(&dir);
    }
}
