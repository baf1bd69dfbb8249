//! NumPy `.npy` arrays (v1–v3 headers) through the `npyz` crate, limited to
//! the dtypes the datasets use: `<f4 <f2 <f8 <u2 |u1` (and their big-endian
//! twins). Fortran-ordered arrays are rejected rather than silently
//! transposed.

use std::path::Path;

use npyz::{half::f16, DType, NpyFile, Order, WriterBuilder};

use crate::error::{read_bytes, write_bytes, DataError, Result};

/// The element data of an array, in the file's own type.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    /// `<f4`
    F32(Vec<f32>),
    /// `<f2`
    F16(Vec<f32>),
    /// `<f8`
    F64(Vec<f64>),
    /// `<u2`
    U16(Vec<u16>),
    /// `|u1`
    U8(Vec<u8>),
}

/// A C-ordered array.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// Shape, outermost first (an image depth map is `[H, W]`).
    pub shape: Vec<usize>,
    /// The elements.
    pub data: NpyData,
}

impl NpyArray {
    /// The elements as f32 (f64 rounds, integers convert exactly).
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            NpyData::F32(v) | NpyData::F16(v) => v.clone(),
            NpyData::F64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U16(v) => v.iter().map(|&x| f32::from(x)).collect(),
            NpyData::U8(v) => v.iter().map(|&x| f32::from(x)).collect(),
        }
    }

    /// Height and width of a 2-D map: shape `[H, W]` or `[H, W, 1]`.
    pub fn image_size(&self, path: &Path) -> Result<(usize, usize)> {
        match self.shape.as_slice() {
            [h, w] | [h, w, 1] => Ok((*w, *h)),
            other => Err(DataError::format(path, format!("expected a 2-D map (H, W), found shape {other:?}"))),
        }
    }
}

/// Reads a `.npy` file.
pub fn read_npy(path: &Path) -> Result<NpyArray> {
    decode_npy(&read_bytes(path)?, path)
}

/// Byte offset of the data and the header length, from the pre-header
/// (v1: u16 length at 8–9; v2/v3: u32 at 8–11). The stated length is always
/// used, whatever padding the writer chose.
fn data_offset(bytes: &[u8], path: &Path) -> Result<usize> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(DataError::format(path, "not a .npy file (bad magic)"));
    }
    match bytes[6] {
        1 => Ok(10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize),
        2 | 3 if bytes.len() >= 12 => Ok(12 + u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize),
        v => Err(DataError::format(path, format!("unsupported or truncated .npy version {v}.{}", bytes[7]))),
    }
}

/// Decodes `.npy` bytes; `path` only names the file in errors.
pub fn decode_npy(bytes: &[u8], path: &Path) -> Result<NpyArray> {
    let offset = data_offset(bytes, path)?;
    if bytes.len() < offset {
        return Err(DataError::format(path, format!("truncated header: needs {offset} bytes, file has {}", bytes.len())));
    }
    let file = NpyFile::new(bytes).map_err(|e| DataError::format(path, format!("bad .npy header: {e}")))?;
    if file.order() == Order::Fortran {
        return Err(DataError::format(path, "fortran_order arrays are not supported: save it C-ordered (np.ascontiguousarray)"));
    }
    // The shape is untrusted: every size computed from it is checked, and
    // compared with the bytes present before npyz allocates the elements.
    let overflow = || DataError::format(path, format!("shape {:?}: the element count overflows", file.shape()));
    let shape: Vec<usize> = file.shape().iter().map(|&d| usize::try_from(d).map_err(|_| overflow())).collect::<Result<_>>()?;
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).ok_or_else(overflow)?;
    let descr = match file.dtype() {
        DType::Plain(ty) => ty.to_string(),
        other => return Err(DataError::format(path, format!("unsupported dtype {}: expected a plain numeric type", other.descr()))),
    };
    let item = match &descr[1..] {
        "f4" => 4,
        "f2" | "u2" => 2,
        "f8" => 8,
        "u1" => 1,
        _ => return Err(DataError::format(path, format!("unsupported dtype `{descr}`: expected <f4, <f2, <f8, <u2 or |u1"))),
    };
    let have = bytes.len() - offset;
    let need = count.checked_mul(item).ok_or_else(overflow)?;
    if have < need {
        return Err(DataError::format(path, format!("truncated: shape {shape:?} of `{descr}` needs {need} data bytes, found {have}")));
    }
    let io = |e: std::io::Error| DataError::format(path, format!("bad .npy data: {e}"));
    let data = match &descr[1..] {
        "f4" => NpyData::F32(file.into_vec::<f32>().map_err(io)?),
        "f2" => NpyData::F16(file.into_vec::<f16>().map_err(io)?.into_iter().map(f16::to_f32).collect()),
        "f8" => NpyData::F64(file.into_vec::<f64>().map_err(io)?),
        "u2" => NpyData::U16(file.into_vec::<u16>().map_err(io)?),
        _ => NpyData::U8(file.into_vec::<u8>().map_err(io)?),
    };
    Ok(NpyArray { shape, data })
}

/// Encodes a C-ordered `<f4` array.
pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len(), "npy shape and data disagree");
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new().default_dtype().shape(&shape).writer(&mut out).begin_nd().expect("writing to memory");
    w.extend(data.iter().copied()).expect("writing to memory");
    w.finish().expect("writing to memory");
    out
}

/// Writes a C-ordered `<f4` array.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    write_bytes(path, &encode_npy_f32(shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-built file: the given version, descr and order, `data` raw.
    fn raw_npy(version: u8, descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
        let order = if fortran { "True" } else { "False" };
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}");
        let pre = if version == 1 { 10 } else { 12 };
        // Pad with spaces to a 64-byte boundary plus a deliberate extra block,
        // so a reader that ignores the stated length would misplace the data.
        while (pre + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push_str(&" ".repeat(64));
        header.push('\n');
        let mut out = b"\x93NUMPY".to_vec();
        out.extend_from_slice(&[version, 0]);
        if version == 1 {
            out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    fn path() -> &'static Path {
        Path::new("/x/depth.npy")
    }

    #[test]
    fn reads_every_dtype_and_header_version() {
        let f4: Vec<u8> = [1.5f32, -2.0, 3.25, 0.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let f8: Vec<u8> = [1.5f64, -2.0, 3.25, 0.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let f2: Vec<u8> = [1.5f32, -2.0, 3.25, 0.0, 5.0, 6.0].iter().flat_map(|v| f16::from_f32(*v).to_le_bytes()).collect();
        let u2: Vec<u8> = [1u16, 2, 300, 0, 65535, 6].iter().flat_map(|v| v.to_le_bytes()).collect();
        let u1: Vec<u8> = vec![1, 2, 3, 0, 255, 6];
        for version in [1, 2, 3] {
            let get = |descr: &str, data: &[u8]| decode_npy(&raw_npy(version, descr, false, "(2, 3)", data), path()).unwrap();
            let a = get("<f4", &f4);
            assert_eq!(a.shape, vec![2, 3]);
            assert_eq!(a.to_f32(), vec![1.5, -2.0, 3.25, 0.0, 5.0, 6.0]);
            assert_eq!(get("<f8", &f8).to_f32(), vec![1.5, -2.0, 3.25, 0.0, 5.0, 6.0]);
            assert_eq!(get("<f2", &f2).to_f32(), vec![1.5, -2.0, 3.25, 0.0, 5.0, 6.0]);
            assert_eq!(get("<u2", &u2).data, NpyData::U16(vec![1, 2, 300, 0, 65535, 6]));
            assert_eq!(get("|u1", &u1).data, NpyData::U8(u1.clone()));
            assert_eq!(get("<f4", &f4).image_size(path()).unwrap(), (3, 2));
        }
    }

    #[test]
    fn fortran_order_is_rejected_clearly() {
        let data = vec![0u8; 24];
        let err = decode_npy(&raw_npy(1, "<f4", true, "(2, 3)", &data), path()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("fortran") && msg.contains("/x/depth.npy"), "{msg}");
    }

    #[test]
    fn truncated_data_and_header_are_errors_naming_the_file() {
        let bytes = raw_npy(1, "<f4", false, "(2, 3)", &[0u8; 24]);
        let err = decode_npy(&bytes[..bytes.len() - 5], path()).unwrap_err();
        assert!(matches!(err, DataError::Format { .. }));
        let msg = err.to_string();
        assert!(msg.contains("truncated") && msg.contains("/x/depth.npy"), "{msg}");
        let err = decode_npy(&bytes[..40], path()).unwrap_err().to_string();
        assert!(err.contains("truncated header"), "{err}");
        assert!(decode_npy(b"nope", path()).unwrap_err().to_string().contains("magic"));
    }

    #[test]
    fn unsupported_dtype_is_named() {
        let err = decode_npy(&raw_npy(1, "<i8", false, "(1,)", &[0u8; 8]), path()).unwrap_err().to_string();
        assert!(err.contains("<i8"), "{err}");
    }

    #[test]
    fn writer_round_trips() {
        let data: Vec<f32> = (0..12).map(|i| i as f32 / 3.0).collect();
        let back = decode_npy(&encode_npy_f32(&[3, 4], &data), path()).unwrap();
        assert_eq!(back.shape, vec![3, 4]);
        assert_eq!(back.data, NpyData::F32(data));
        assert!(NpyArray { shape: vec![2, 2, 2], data: NpyData::U8(vec![0; 8]) }.image_size(path()).is_err());
    }

    #[test]
    fn huge_shapes_are_refused_before_allocating() {
        // (2⁶², 4) overflows the element count; (2⁴⁰,) of f8 needs 8 TiB.
        for (shape, word) in
            [("(4611686018427387904, 4)", "overflow"), ("(18446744073709551615, 18446744073709551615)", "overflow"), ("(1099511627776,)", "truncated")]
        {
            let err = decode_npy(&raw_npy(1, "<f8", false, shape, &[0u8; 16]), path()).unwrap_err();
            assert!(matches!(err, DataError::Format { .. }), "{err:?}");
            let msg = err.to_string();
            assert!(msg.contains("/x/depth.npy") && msg.contains(word), "{shape}: {msg}");
        }
        // A header length beyond the file.
        let mut bytes = raw_npy(2, "<f4", false, "(1,)", &[0u8; 4]);
        bytes[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        let msg = decode_npy(&bytes, path()).unwrap_err().to_string();
        assert!(msg.contains("truncated header"), "{msg}");
    }
}
