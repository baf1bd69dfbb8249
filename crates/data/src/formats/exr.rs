//! Single-channel float depth in OpenEXR, via the `exr` crate.

use std::io::Cursor;
use std::path::Path;

use exr::meta::MetaData;
use exr::prelude::traits::{ReadChannels, ReadLayers};
use exr::prelude::{read, Image, SpecificChannels, Vec2, WritableImage};

use crate::error::{read_bytes, DataError, Result};
use crate::formats::raster::check_claimed_size;

/// Channel names tried in order when a file has several channels.
const DEPTH_CHANNELS: [&str; 4] = ["Z", "Y", "R", "depth"];

/// Reads the depth channel of an EXR (the only channel, else the first of
/// `Z`, `Y`, `R`, `depth`): (width, height, row-major values).
pub fn read_exr_depth(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    decode_exr_depth(&read_bytes(path)?, path)
}

/// Decodes EXR bytes as [`read_exr_depth`] does; `path` only names the file
/// in errors. Every layer's claimed size is checked (as an image's is,
/// [`check_claimed_size`]) before any pixel is read.
pub fn decode_exr_depth(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let bad = |e: exr::error::Error| DataError::format(path, format!("bad EXR: {e}"));
    let meta = MetaData::read_from_buffered(Cursor::new(bytes), false).map_err(bad)?;
    for header in &meta.headers {
        let (w, h) = (header.layer_size.width() as u64, header.layer_size.height() as u64);
        let per_pixel: u64 = header.channels.list.iter().map(|c| c.sample_type.bytes_per_sample() as u64).sum();
        let decoded = w.saturating_mul(h).saturating_mul(per_pixel);
        check_claimed_size(path, w, h, decoded, bytes.len() as u64)?;
    }
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .non_parallel()
        .from_buffered(Cursor::new(bytes))
        .map_err(bad)?;
    let layer = image.layer_data;
    let (width, height) = (layer.size.x(), layer.size.y());
    let list = &layer.channel_data.list;
    let channel = if list.len() == 1 {
        &list[0]
    } else {
        DEPTH_CHANNELS.iter().find_map(|name| list.iter().find(|c| c.name.to_string() == *name)).ok_or_else(|| {
            let names: Vec<String> = list.iter().map(|c| c.name.to_string()).collect();
            DataError::format(path, format!("no depth channel among {names:?}"))
        })?
    };
    let values: Vec<f32> = channel.sample_data.values_as_f32().collect();
    if Some(values.len()) != width.checked_mul(height) {
        return Err(DataError::format(path, format!("channel has {} values for {width}×{height}", values.len())));
    }
    Ok((width, height, values))
}

/// Writes depth as a single f32 channel `Z`.
pub fn write_exr_depth(path: &Path, width: usize, height: usize, data: &[f32]) -> Result<()> {
    assert_eq!(data.len(), width * height, "EXR depth size");
    let channels = SpecificChannels::build().with_channel("Z").with_pixel_fn(|p: Vec2<usize>| (data[p.y() * width + p.x()],));
    crate::error::write_atomically(path, |tmp| {
        Image::from_channels((width, height), channels).write().to_file(tmp).map_err(|e| DataError::format(path, format!("cannot write EXR: {e}")))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_is_exact_including_non_finite() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.exr");
        let (w, h) = (7, 5);
        let mut data: Vec<f32> = (0..w * h).map(|i| 0.1 + i as f32 * 1.37).collect();
        data[3] = f32::INFINITY;
        data[4] = 0.0;
        write_exr_depth(&path, w, h, &data).unwrap();
        let (rw, rh, back) = read_exr_depth(&path).unwrap();
        assert_eq!((rw, rh), (w, h));
        assert_eq!(back, data);
    }

    #[test]
    fn missing_and_garbage_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.exr");
        assert!(matches!(read_exr_depth(&missing), Err(DataError::MissingFile { .. })));
        let bad = dir.path().join("bad.exr");
        std::fs::write(&bad, b"not an exr").unwrap();
        let msg = read_exr_depth(&bad).unwrap_err().to_string();
        assert!(msg.contains("bad.exr"), "{msg}");
    }
}
