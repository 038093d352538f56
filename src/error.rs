//! One error type for the whole engine. Every variant says *where* (file, line,
//! tensor name) and *what* went wrong, so the CLI can print it and exit non-zero.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed at the OS level.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its contents are wrong. `line` is 1-based when known.
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    Format {
        path: PathBuf,
        line: Option<usize>,
        message: String,
    },
    /// A weight tensor is missing, mis-shaped or of the wrong type.
    #[error("weights: tensor `{name}`: {message}")]
    Tensor { name: String, message: String },
    /// No usable GPU adapter, or the device refused a request.
    #[error("gpu: {0}")]
    Gpu(String),
    /// A buffer larger than the device allows in one storage binding.
    #[error(
        "device limit: a buffer of {} MiB is over this device's {} MiB per storage binding (WebGPU's default is 128 MiB)",
        needed >> 20,
        limit >> 20
    )]
    DeviceLimit { needed: u64, limit: u64 },
    /// A view that needs more device memory than the budget allows, even tiled.
    #[error(
        "memory budget: this view needs {} MiB of device memory even with the smallest tiles, over the budget of {} MiB (--max-gpu-memory)",
        needed >> 20,
        budget >> 20
    )]
    MemoryBudget { needed: u64, budget: u64 },
    /// Caller passed arguments that cannot work together.
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    pub fn format(path: impl AsRef<Path>, line: Option<usize>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            line,
            message: message.into(),
        }
    }
    pub fn tensor(name: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Tensor {
            name: name.into(),
            message: message.into(),
        }
    }
}
