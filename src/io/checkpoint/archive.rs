//! Access to the zip archive `torch.save` writes (entries are stored, not compressed).

use std::fs::File;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// An open checkpoint archive: the zip reader, the file's length (which bounds every
/// entry) and its path (for error messages).
pub(super) struct Archive<'p> {
    zip: zip::ZipArchive<File>,
    len: u64,
    path: &'p Path,
}

impl<'p> Archive<'p> {
    pub(super) fn open(path: &'p Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let zip = zip::ZipArchive::new(file).map_err(|e| {
            Error::format(
                path,
                None,
                format!("not a readable zip archive (truncated or not a PyTorch ≥1.6 checkpoint?): {e}"),
            )
        })?;
        Ok(Archive { zip, len, path })
    }

    /// Length of the archive file in bytes.
    pub(super) fn len(&self) -> u64 {
        self.len
    }

    /// The error for this archive carrying `msg`.
    pub(super) fn error(&self, msg: String) -> Error {
        Error::format(self.path, None, msg)
    }

    /// The name of the pickle (`data.pkl` or `<name>/data.pkl`, the shortest if several).
    pub(super) fn pickle_name(&self) -> Result<String> {
        self.zip
            .file_names()
            .filter(|n| *n == "data.pkl" || (n.ends_with("/data.pkl") && n.matches('/').count() == 1))
            .min_by_key(|n| n.len())
            .map(str::to_owned)
            .ok_or_else(|| Error::format(self.path, None, "zip archive has no `<name>/data.pkl`: not a PyTorch checkpoint"))
    }

    /// Refuses an archive whose `<prefix>byteorder` entry (if any) is not `little`.
    pub(super) fn check_byte_order(&mut self, prefix: &str) -> Result<()> {
        let bo_name = format!("{prefix}byteorder");
        if self.zip.index_for_name(&bo_name).is_none() {
            return Ok(());
        }
        let bo = self.read(&bo_name, 64)?;
        if bo.trim_ascii() != b"little" {
            return Err(self.error(format!(
                "byte order `{}` is not supported (only little)",
                String::from_utf8_lossy(&bo)
            )));
        }
        Ok(())
    }

    /// Reads the archive entry `name`, refusing more than `limit` bytes. Entries are stored
    /// (not compressed), so none can hold more than the archive's length: the buffer
    /// reserved up front is bounded by that, whatever size the entry's header claims.
    pub(super) fn read(&mut self, name: &str, limit: u64) -> Result<Vec<u8>> {
        let path = self.path;
        let mut f = self
            .zip
            .by_name(name)
            .map_err(|e| Error::format(path, None, format!("checkpoint entry `{name}`: {e}")))?;
        let declared = f.size();
        if declared > limit {
            return Err(Error::format(
                path,
                None,
                format!("checkpoint entry `{name}` is {declared} bytes, more than the {limit} expected"),
            ));
        }
        let mut buf = Vec::with_capacity(declared.min(self.len).min(64 << 20) as usize);
        f.by_ref().take(limit + 1).read_to_end(&mut buf).map_err(|e| {
            Error::format(
                path,
                None,
                format!("checkpoint entry `{name}` cannot be read (truncated or compressed?): {e}"),
            )
        })?;
        if buf.len() as u64 > limit {
            return Err(Error::format(
                path,
                None,
                format!("checkpoint entry `{name}` is larger than the {limit} bytes expected"),
            ));
        }
        Ok(buf)
    }
}
