//! PLY point clouds: written as `binary_little_endian 1.0` with one vertex
//! element of `float x y z` and `uchar red green blue` (what MeshLab,
//! CloudCompare and Open3D read); the header reader accepts any PLY so tests
//! and tools can check what was written.

use std::path::Path;

use crate::error::{read_bytes, write_bytes, DataError, Result};

/// The vertex part of a PLY header.
#[derive(Clone, Debug, PartialEq)]
pub struct PlyHeader {
    /// `ascii`, `binary_little_endian` or `binary_big_endian`.
    pub format: String,
    /// Number of vertices.
    pub vertex_count: usize,
    /// (type, name) of each vertex property, in order, e.g. `("float", "x")`.
    pub properties: Vec<(String, String)>,
    /// Bytes up to and including `end_header\n`.
    pub header_len: usize,
}

/// Encodes a coloured point cloud as binary little-endian PLY.
/// Panics if `points` and `colors` differ in length.
pub fn encode_ply(points: &[[f32; 3]], colors: &[[u8; 3]]) -> Vec<u8> {
    assert_eq!(points.len(), colors.len(), "one colour per point");
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by ramdepth\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + 15 * points.len());
    out.extend_from_slice(header.as_bytes());
    for (p, c) in points.iter().zip(colors) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}

/// Writes a coloured point cloud (binary little-endian PLY).
pub fn write_ply(path: &Path, points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<()> {
    if points.len() != colors.len() {
        return Err(DataError::Invalid(format!("{}: {} points but {} colours", path.display(), points.len(), colors.len())));
    }
    write_bytes(path, &encode_ply(points, colors))
}

fn scalar_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

/// Parses a PLY header; `path` names the file in errors. For binary files
/// with scalar vertex properties, checks that the vertex data is all there.
pub fn decode_ply_header(bytes: &[u8], path: &Path) -> Result<PlyHeader> {
    let end = bytes.windows(11).position(|w| w == b"end_header\n").ok_or_else(|| DataError::format(path, "truncated or not a PLY: no `end_header` line"))?;
    let header_len = end + 11;
    let text = String::from_utf8_lossy(&bytes[..end]);
    let mut lines = text.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(DataError::format(path, "not a PLY: the first line is not `ply`"));
    }
    let (mut format, mut vertex_count, mut properties) = (None, None, Vec::new());
    let mut in_vertex = false;
    let mut other_before_vertex = false;
    for line in lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", fmt, _version] => format = Some(fmt.to_string()),
            ["element", "vertex", n] => {
                vertex_count = Some(n.parse().map_err(|_| DataError::format(path, format!("bad vertex count `{n}`")))?);
                in_vertex = true;
            }
            ["element", ..] => {
                if vertex_count.is_none() {
                    other_before_vertex = true;
                }
                in_vertex = false;
            }
            ["property", rest @ ..] if in_vertex => {
                let name = rest.last().copied().unwrap_or("");
                let ty = rest[..rest.len().saturating_sub(1)].join(" ");
                properties.push((ty, name.to_string()));
            }
            _ => {}
        }
    }
    let format = format.ok_or_else(|| DataError::format(path, "PLY header has no `format` line"))?;
    let vertex_count: usize = vertex_count.ok_or_else(|| DataError::format(path, "PLY header has no `element vertex` line"))?;
    if format != "ascii" && !other_before_vertex {
        let sizes: Option<Vec<usize>> = properties.iter().map(|(t, _)| scalar_size(t)).collect();
        if let Some(sizes) = sizes {
            let have = bytes.len() - header_len;
            let Some(need) = vertex_count.checked_mul(sizes.iter().sum::<usize>()) else {
                return Err(DataError::format(path, format!("truncated: {vertex_count} vertices need more data bytes than fit in memory, found {have}")));
            };
            if have < need {
                return Err(DataError::format(path, format!("truncated: {vertex_count} vertices need {need} data bytes, found {have}")));
            }
        }
    }
    Ok(PlyHeader { format, vertex_count, properties, header_len })
}

/// Reads a PLY header ([`decode_ply_header`]).
pub fn read_ply_header(path: &Path) -> Result<PlyHeader> {
    decode_ply_header(&read_bytes(path)?, path)
}

/// A PLY's points and their colours.
pub type PlyPoints = (Vec<[f32; 3]>, Vec<[u8; 3]>);

/// Reads the points and colours of a PLY in the layout [`write_ply`] writes
/// (anything else is a format error).
pub fn read_ply(path: &Path) -> Result<PlyPoints> {
    decode_ply(&read_bytes(path)?, path)
}

/// Decodes PLY bytes as [`read_ply`] does; `path` only names the file in errors.
pub fn decode_ply(bytes: &[u8], path: &Path) -> Result<PlyPoints> {
    let header = decode_ply_header(bytes, path)?;
    let expected: Vec<(String, String)> = [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]
        .iter()
        .map(|(t, n)| (t.to_string(), n.to_string()))
        .collect();
    if header.format != "binary_little_endian" || header.properties != expected {
        return Err(DataError::format(path, "only binary little-endian PLY with float x y z and uchar red green blue is read"));
    }
    let body = &bytes[header.header_len..];
    if body.len() / 15 < header.vertex_count {
        return Err(DataError::format(
            path,
            format!("truncated: {} vertices need {} data bytes, found {}", header.vertex_count, header.vertex_count.saturating_mul(15), body.len()),
        ));
    }
    let (mut points, mut colors) = (Vec::with_capacity(header.vertex_count), Vec::with_capacity(header.vertex_count));
    for v in body.chunks_exact(15).take(header.vertex_count) {
        let f = |i: usize| f32::from_le_bytes([v[4 * i], v[4 * i + 1], v[4 * i + 2], v[4 * i + 3]]);
        points.push([f(0), f(1), f(2)]);
        colors.push([v[12], v[13], v[14]]);
    }
    Ok((points, colors))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
        ((0..5).map(|i| [i as f32, -0.5 * i as f32, 1e3 + i as f32]).collect(), (0..5).map(|i| [i as u8, 255 - i as u8, 7]).collect())
    }

    #[test]
    fn ply_round_trips_and_the_header_describes_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out/cloud.ply");
        let (pts, cols) = cloud();
        write_ply(&p, &pts, &cols).unwrap();
        let h = read_ply_header(&p).unwrap();
        assert_eq!(h.format, "binary_little_endian");
        assert_eq!(h.vertex_count, 5);
        let names: Vec<&str> = h.properties.iter().map(|(_, n)| n.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "red", "green", "blue"]);
        assert_eq!(h.properties[0].0, "float");
        assert_eq!(h.properties[3].0, "uchar");
        assert_eq!(std::fs::metadata(&p).unwrap().len() as usize, h.header_len + 15 * 5);
        assert_eq!(read_ply(&p).unwrap(), (pts, cols));
    }

    #[test]
    fn ply_truncated_files_are_clear_errors() {
        let (pts, cols) = cloud();
        let bytes = encode_ply(&pts, &cols);
        let msg = decode_ply_header(&bytes[..bytes.len() - 1], Path::new("/c.ply")).unwrap_err().to_string();
        assert!(msg.contains("/c.ply") && msg.contains("truncated") && msg.contains("75"), "{msg}");
        let msg = decode_ply_header(&bytes[..40], Path::new("/c.ply")).unwrap_err().to_string();
        assert!(msg.contains("end_header"), "{msg}");
        assert!(decode_ply_header(b"plx\nend_header\n", Path::new("a")).unwrap_err().to_string().contains("not a PLY"));
    }

    #[test]
    fn ply_empty_cloud_and_length_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.ply");
        write_ply(&p, &[], &[]).unwrap();
        assert_eq!(read_ply_header(&p).unwrap().vertex_count, 0);
        assert!(write_ply(&p, &[[0.0; 3]], &[]).unwrap_err().to_string().contains("1 points but 0 colours"));
    }

    #[test]
    fn ply_ascii_headers_of_other_tools_are_read() {
        let text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty list uchar int idx\nelement face 0\nend_header\n1\n2\n";
        let h = decode_ply_header(text, Path::new("a")).unwrap();
        assert_eq!((h.format.as_str(), h.vertex_count), ("ascii", 2));
        assert_eq!(h.properties[1], ("list uchar int".to_string(), "idx".to_string()));
    }

    #[test]
    fn ply_huge_vertex_counts_are_refused() {
        for n in ["18446744073709551615", "4611686018427387904", "1000000000000"] {
            let text = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n");
            let msg = decode_ply_header(text.as_bytes(), Path::new("/c.ply")).unwrap_err().to_string();
            assert!(msg.contains("/c.ply") && msg.contains(n), "{msg}");
            let msg = decode_ply(text.as_bytes(), Path::new("/c.ply")).unwrap_err().to_string();
            assert!(msg.contains("/c.ply") && msg.contains(n), "{msg}");
        }
    }
}
