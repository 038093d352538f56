//! Multi-channel OpenEXR files (32-bit float channels, one layer) through the
//! `exr` crate: the DDL-MVS mixture maps per view.

use std::io::Cursor;
use std::path::Path;

use exr::prelude::*;

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;

/// Writes `channels` (name, `w*h` values row-major, top row first) as one
/// layer of float channels, atomically. EXR stores channels sorted by name.
pub fn write_exr_channels(path: &Path, w: usize, h: usize, channels: &[(&str, &[f32])]) -> Result<()> {
    if channels.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: an EXR file needs at least one channel",
            path.display()
        )));
    }
    for (name, data) in channels {
        if data.len() != w * h {
            return Err(Error::format(
                path,
                None,
                format!("EXR channel {name}: {w}x{h} needs {} values, got {}", w * h, data.len()),
            ));
        }
    }
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = channels
        .iter()
        .map(|(name, data)| AnyChannel::new(*name, FlatSamples::F32(data.to_vec())))
        .collect();
    let layer = Layer::new((w, h), LayerAttributes::default(), Encoding::FAST_LOSSLESS, AnyChannels::sort(list));
    let image = Image::from_layer(layer);
    let mut bytes = Cursor::new(Vec::new());
    image
        .write()
        .to_buffered(&mut bytes)
        .map_err(|e| Error::format(path, None, format!("EXR encoding failed: {e}")))?;
    write_atomic(path, bytes.get_ref())
}

/// `((width, height), [(channel name, planar values)])` of an EXR file.
pub type ExrImage = ((usize, usize), Vec<(String, Vec<f32>)>);

/// Reads every channel of the first layer as f32: (name, values), plus (w, h).
pub fn read_exr_channels(path: &Path) -> Result<ExrImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_exr_channels(&bytes, path)
}

/// [`read_exr_channels`] of a file in memory; `path` is only used in error messages.
pub fn parse_exr_channels(bytes: &[u8], path: &Path) -> Result<ExrImage> {
    check_declared_sizes(bytes, path)?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| Error::format(path, None, format!("not a readable EXR file: {e}")))?;
    let layer = image.layer_data;
    let size = (layer.size.x(), layer.size.y());
    let channels = layer
        .channel_data
        .list
        .into_iter()
        .map(|c| {
            let v: Vec<f32> = match c.sample_data {
                FlatSamples::F32(v) => v,
                FlatSamples::F16(v) => v.into_iter().map(f32::from).collect(),
                FlatSamples::U32(v) => v.into_iter().map(|x| x as f32).collect(),
            };
            (c.name.to_string(), v)
        })
        .collect();
    Ok((size, channels))
}

/// The most decoded bytes one stored byte can become under `c`; `None` for the
/// compressions whose expansion has no useful bound (they are refused).
fn max_expansion(c: Compression) -> Option<u64> {
    Some(match c {
        Compression::Uncompressed => 1,
        Compression::RLE => 64,                                              // runs of at most 127 bytes in 2
        Compression::B44 | Compression::B44A => 11,                          // a flat 4x4 block of halves: 32 bytes in 3
        Compression::PIZ => 1024,                                            // Huffman with run codes: ~410:1 at most
        Compression::ZIP1 | Compression::ZIP16 | Compression::PXR24 => 1400, // deflate: 1032:1; PXR24 keeps 3 of 4 bytes
        _ => return None,
    })
}

/// Refuses a file whose headers declare more pixel data, or more chunks, than its
/// bytes can hold, before the decoder allocates anything for them: the largest level
/// of each layer (what is read) must fit in the file under its compression's largest
/// expansion, and every chunk needs at least 16 bytes (offset-table entry and header).
fn check_declared_sizes(bytes: &[u8], path: &Path) -> Result<()> {
    let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
        .map_err(|e| Error::format(path, None, format!("not a readable EXR file: {e}")))?;
    let len = bytes.len() as u64;
    let mut chunks = 0u64;
    let mut stored = 0u64;
    for (i, h) in meta.headers.iter().enumerate() {
        chunks = chunks.saturating_add(h.chunk_count as u64);
        if h.deep {
            continue; // deep layers are not read (an error follows)
        }
        let ratio = max_expansion(h.compression).ok_or_else(|| {
            Error::format(
                path,
                None,
                format!(
                    "EXR layer {i}: {} is not supported (its expansion has no useful bound)",
                    h.compression
                ),
            )
        })?;
        let (w, ht) = (h.layer_size.x() as u64, h.layer_size.y() as u64);
        let mut decoded = 0u64;
        for c in &h.channels.list {
            let (sx, sy) = (c.sampling.x().max(1) as u64, c.sampling.y().max(1) as u64);
            let samples = (w / sx).saturating_mul(ht / sy);
            decoded = decoded.saturating_add(samples.saturating_mul(c.sample_type.bytes_per_sample() as u64));
        }
        stored = stored.saturating_add(decoded.div_ceil(ratio));
    }
    if chunks.saturating_mul(16) > len || stored > len {
        return Err(Error::format(
            path,
            None,
            format!(
                "EXR headers declare {chunks} chunks and pixel data needing at least {stored} stored bytes, \
                 more than the file's {len} bytes can hold (truncated or corrupt)"
            ),
        ));
    }
    Ok(())
}
