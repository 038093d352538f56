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
        return Err(Error::Invalid(format!("{}: an EXR file needs at least one channel", path.display())));
    }
    for (name, data) in channels {
        if data.len() != w * h {
            return Err(Error::format(path, None, format!("EXR channel {name}: {w}x{h} needs {} values, got {}", w * h, data.len())));
        }
    }
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> =
        channels.iter().map(|(name, data)| AnyChannel::new(*name, FlatSamples::F32(data.to_vec()))).collect();
    let layer = Layer::new((w, h), LayerAttributes::default(), Encoding::FAST_LOSSLESS, AnyChannels::sort(list));
    let image = Image::from_layer(layer);
    let mut bytes = Cursor::new(Vec::new());
    image.write().to_buffered(&mut bytes).map_err(|e| Error::format(path, None, format!("EXR encoding failed: {e}")))?;
    write_atomic(path, bytes.get_ref())
}

/// `((width, height), [(channel name, planar values)])` of an EXR file.
pub type ExrImage = ((usize, usize), Vec<(String, Vec<f32>)>);

/// Reads every channel of the first layer as f32: (name, values), plus (w, h).
pub fn read_exr_channels(path: &Path) -> Result<ExrImage> {
    let image = read_first_flat_layer_from_file(path).map_err(|e| Error::format(path, None, format!("not a readable EXR file: {e}")))?;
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
