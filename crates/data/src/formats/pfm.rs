//! Portable Float Map: `Pf` (1 channel) or `PF` (3, interleaved), `W H`,
//! scale (negative = little-endian), then f32 rows stored bottom to top.

use std::path::Path;

use crate::error::{read_bytes, write_bytes, DataError, Result};

/// A decoded PFM, rows top to bottom, channels interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct Pfm {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// 1 (`Pf`) or 3 (`PF`).
    pub channels: usize,
    /// `height · width · channels` values, top row first.
    pub data: Vec<f32>,
}

/// Reads a PFM file.
pub fn read_pfm(path: &Path) -> Result<Pfm> {
    decode_pfm(&read_bytes(path)?, path)
}

/// Decodes PFM bytes; `path` only names the file in errors.
pub fn decode_pfm(bytes: &[u8], path: &Path) -> Result<Pfm> {
    // Three header lines; the binary data starts right after the third '\n'.
    let mut pos = 0;
    let mut next_line = |what: &str| -> Result<String> {
        let end = bytes[pos..].iter().position(|&b| b == b'\n').ok_or_else(|| DataError::format(path, format!("truncated header: no {what} line")))?;
        let line = String::from_utf8_lossy(&bytes[pos..pos + end]).trim().to_string();
        pos += end + 1;
        Ok(line)
    };
    let magic = next_line("magic")?;
    let channels = match magic.as_str() {
        "Pf" => 1,
        "PF" => 3,
        other => return Err(DataError::format(path, format!("not a PFM: magic `{other}`, expected `Pf` or `PF`"))),
    };
    let dims = next_line("size")?;
    let wh: Vec<usize> = dims.split_whitespace().filter_map(|t| t.parse().ok()).collect();
    if wh.len() != 2 || dims.split_whitespace().count() != 2 {
        return Err(DataError::format(path, format!("bad size line `{dims}`, expected `W H`")));
    }
    let (width, height) = (wh[0], wh[1]);
    let scale_line = next_line("scale")?;
    let scale: f64 = scale_line.parse().map_err(|_| DataError::parse(path, 3, format!("bad scale `{scale_line}`, expected a number")))?;
    // Its sign is the byte order: NaN has none, and an infinite or zero
    // scale is no file's that was written as one.
    if !scale.is_finite() || scale == 0.0 {
        return Err(DataError::parse(path, 3, format!("scale `{scale_line}`: expected a finite non-zero number (negative: little-endian)")));
    }
    let little = scale < 0.0;
    let body = &bytes[pos..];
    // The header's size is checked against the bytes present before anything
    // is allocated; the arithmetic is checked since the header is untrusted.
    let need = width.checked_mul(height).and_then(|n| n.checked_mul(channels)).and_then(|n| n.checked_mul(4));
    let Some(need) = need else {
        return Err(DataError::format(path, format!("header claims {width}×{height}×{channels} values: the size overflows")));
    };
    if body.len() < need {
        return Err(DataError::format(path, format!("truncated: {width}×{height}×{channels} needs {need} data bytes, found {}", body.len())));
    }
    let n = need / 4;
    let mut data = vec![0f32; n];
    // With no value (a zero side) the other side may be anything: skip the
    // row arithmetic rather than overflow it.
    let row = if n > 0 { width * channels } else { 0 };
    if row > 0 {
        // The file's first row is the image's bottom row.
        for (file_row, bytes) in body[..4 * n].chunks_exact(4 * row).enumerate() {
            let dst = &mut data[(height - 1 - file_row) * row..(height - file_row) * row];
            for (d, c) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
                let b = [c[0], c[1], c[2], c[3]];
                *d = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
            }
        }
    }
    Ok(Pfm { width, height, channels, data })
}

/// Encodes a PFM (little-endian, scale −1), rows written bottom to top.
pub fn encode_pfm(pfm: &Pfm, little_endian: bool) -> Vec<u8> {
    assert!(pfm.channels == 1 || pfm.channels == 3, "PFM holds 1 or 3 channels");
    assert_eq!(pfm.data.len(), pfm.width * pfm.height * pfm.channels, "PFM data size");
    let magic = if pfm.channels == 1 { "Pf" } else { "PF" };
    let scale = if little_endian { "-1.0" } else { "1.0" };
    let mut out = format!("{magic}\n{} {}\n{scale}\n", pfm.width, pfm.height).into_bytes();
    let row = pfm.width * pfm.channels;
    for r in (0..pfm.height).rev() {
        for v in &pfm.data[r * row..(r + 1) * row] {
            out.extend_from_slice(&if little_endian { v.to_le_bytes() } else { v.to_be_bytes() });
        }
    }
    out
}

/// Writes a single-channel little-endian PFM.
pub fn write_pfm(path: &Path, width: usize, height: usize, data: &[f32]) -> Result<()> {
    let pfm = Pfm { width, height, channels: 1, data: data.to_vec() };
    write_bytes(path, &encode_pfm(&pfm, true))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(channels: usize) -> Pfm {
        let (width, height) = (3, 2);
        let data = (0..width * height * channels).map(|i| i as f32 * 0.5 - 1.0).collect();
        Pfm { width, height, channels, data }
    }

    #[test]
    fn round_trip_both_endiannesses_and_channel_counts() {
        for channels in [1, 3] {
            for little in [true, false] {
                let p = sample(channels);
                let back = decode_pfm(&encode_pfm(&p, little), Path::new("x.pfm")).unwrap();
                assert_eq!(back, p, "channels {channels} little {little}");
            }
        }
    }

    #[test]
    fn a_scale_without_a_byte_order_is_refused_naming_the_line() {
        for scale in ["nan", "NaN", "-nan", "inf", "-inf", "0", "-0.0", "1e400"] {
            let mut bytes = format!("Pf\n1 1\n{scale}\n").into_bytes();
            bytes.extend_from_slice(&1.0f32.to_le_bytes());
            let err = decode_pfm(&bytes, Path::new("d.pfm")).unwrap_err().to_string();
            assert!(err.starts_with("d.pfm:3: scale") && err.contains("finite non-zero"), "{scale}: {err}");
        }
        let err = decode_pfm(b"Pf\n1 1\nbig\n\0\0\0\0", Path::new("d.pfm")).unwrap_err().to_string();
        assert!(err.starts_with("d.pfm:3: bad scale `big`"), "{err}");
    }

    #[test]
    fn rows_are_stored_bottom_to_top() {
        // Hand-made file: first stored row is the bottom image row.
        let mut bytes = b"Pf\n2 2\n-1.0\n".to_vec();
        for v in [3.0f32, 4.0, 1.0, 2.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let p = decode_pfm(&bytes, Path::new("x.pfm")).unwrap();
        assert_eq!(p.data, vec![1.0, 2.0, 3.0, 4.0]);
        // Big-endian with a non-unit positive scale.
        let mut be = b"Pf\n1 1\n2.5\n".to_vec();
        be.extend_from_slice(&7.25f32.to_be_bytes());
        assert_eq!(decode_pfm(&be, Path::new("y.pfm")).unwrap().data, vec![7.25]);
    }

    #[test]
    fn truncated_data_is_a_format_error_naming_the_file() {
        let bytes = encode_pfm(&sample(1), true);
        let err = decode_pfm(&bytes[..bytes.len() - 3], Path::new("/d/depth.pfm")).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, DataError::Format { .. }));
        assert!(msg.contains("/d/depth.pfm") && msg.contains("truncated"), "{msg}");
    }

    #[test]
    fn bad_magic_and_size_are_rejected() {
        assert!(decode_pfm(b"P6\n1 1\n-1\n", Path::new("a")).unwrap_err().to_string().contains("magic"));
        assert!(decode_pfm(b"Pf\n1\n-1\n", Path::new("a")).unwrap_err().to_string().contains("size"));
        assert!(decode_pfm(b"Pf\n1 1\n", Path::new("a")).unwrap_err().to_string().contains("truncated header"));
    }

    #[test]
    fn huge_header_sizes_are_refused_before_allocating() {
        // 2³¹×2³¹ fits in usize but needs far more data than the file holds;
        // 2³²×2³² and u64::MAX×2 overflow usize arithmetic.
        for (magic, dims) in
            [("Pf", "2147483648 2147483648"), ("PF", "2147483648 2147483648"), ("Pf", "4294967296 4294967296"), ("PF", "18446744073709551615 2")]
        {
            let bytes = format!("{magic}\n{dims}\n-1.0\n\0\0\0\0").into_bytes();
            let err = decode_pfm(&bytes, Path::new("/d/huge.pfm")).unwrap_err();
            assert!(matches!(err, DataError::Format { .. }), "{err:?}");
            let msg = err.to_string();
            assert!(msg.contains("/d/huge.pfm") && msg.contains(&dims.replace(' ', "×")), "{msg}");
        }
    }
}
