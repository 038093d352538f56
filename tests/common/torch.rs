//! Pieces of hand-made torch checkpoints (zip archives holding a pickle),
//! shared by the checkpoint tests and the parser fuzzing.

use std::io::Write;

/// One tensor of a hand-made checkpoint: its name in the state dict, the
/// storage it views (class such as `FloatStorage`, archive key, elements)
/// and the view on it (offset, size and stride, in elements).
pub struct TorchTensor<'a> {
    pub name: &'a str,
    pub storage: &'a str,
    pub key: &'a str,
    pub numel: u32,
    pub offset: u32,
    pub size: &'a [u32],
    pub stride: &'a [u32],
}

/// A zip archive of `entries` (name, bytes), stored uncompressed as torch.save writes it.
pub fn stored_zip<N: AsRef<str>, D: AsRef<[u8]>>(entries: &[(N, D)]) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        z.start_file(name.as_ref(), opts).unwrap();
        z.write_all(data.as_ref()).unwrap();
    }
    z.finish().unwrap().into_inner()
}
