//! UnrealStereo4K per-frame files: `Extrinsics{v}/{idx:05d}.txt` (two lines:
//! 9 floats of K, 12 floats of the 3×4 world-to-camera [R|t]) and disparity
//! maps, either full-resolution f32 `.npy` or RAMDepth's quarter-resolution
//! uint16 PNG (disparity × 256).

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{read_text, write_bytes, DataError, Result};
use crate::geometry::{Mat3, Mat4};

/// Disparity below which the quarter-resolution PNG's pixels are sky.
pub const SKY_DISPARITY: f32 = 1.0;
/// RAMDepth clamps quarter-resolution disparities to at least this.
pub const MIN_PNG_DISPARITY: f32 = 2.0;
/// The stereo metric's depth floor: disp = fx·B / max(d, 0.1).
pub const MIN_METRIC_DEPTH: f32 = 0.1;

/// One camera of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct UnrealCamera {
    /// K at the resolution of the original (4K) images.
    pub intrinsic: Mat3,
    /// World-to-camera.
    pub extrinsic: Mat4,
}

/// Reads an extrinsics file.
pub fn read_unreal_camera(path: &Path) -> Result<UnrealCamera> {
    parse_unreal_camera(&read_text(path)?, path)
}

/// Parses extrinsics-file text; `path` only names the file in errors.
pub fn parse_unreal_camera(text: &str, path: &Path) -> Result<UnrealCamera> {
    let lines: Vec<(usize, &str)> = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty()).collect();
    if lines.len() != 2 {
        return Err(DataError::parse(path, lines.last().map_or(1, |l| l.0), format!("{} lines, expected 2 (K, then [R|t])", lines.len())));
    }
    let values = |(n, l): (usize, &str), want: usize, what: &str| -> Result<Vec<f64>> {
        let v: Vec<f64> = l
            .split_whitespace()
            .map(|t| match t.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(DataError::parse(path, n, format!("`{t}` is not a finite number"))),
            })
            .collect::<Result<_>>()?;
        if v.len() != want {
            return Err(DataError::parse(path, n, format!("{what} has {} values, expected {want}", v.len())));
        }
        Ok(v)
    };
    let k = values(lines[0], 9, "K")?;
    for (what, f) in [("fx", k[0]), ("fy", k[4])] {
        if f <= 0.0 {
            return Err(DataError::parse(path, lines[0].0, format!("K's focal length {what} is {f}, expected a positive number of pixels")));
        }
    }
    let rt = values(lines[1], 12, "[R|t]")?;
    let mut extrinsic = crate::geometry::IDENTITY4;
    for r in 0..3 {
        for c in 0..4 {
            extrinsic[r][c] = rt[4 * r + c];
        }
    }
    Ok(UnrealCamera { intrinsic: std::array::from_fn(|r| std::array::from_fn(|c| k[3 * r + c])), extrinsic })
}

/// Writes an extrinsics file.
pub fn write_unreal_camera(path: &Path, camera: &UnrealCamera) -> Result<()> {
    let mut s = String::new();
    let k: Vec<String> = camera.intrinsic.iter().flatten().map(|v| v.to_string()).collect();
    writeln!(s, "{}", k.join(" ")).unwrap();
    let rt: Vec<String> = camera.extrinsic[..3].iter().flatten().map(|v| v.to_string()).collect();
    writeln!(s, "{}", rt.join(" ")).unwrap();
    write_bytes(path, s.as_bytes())
}

/// The stereo baseline B = |t₀ₓ − t₁ₓ| of a rectified pair.
pub fn baseline(left: &Mat4, right: &Mat4) -> f64 {
    (left[0][3] - right[0][3]).abs()
}

/// Depth from full-resolution disparity: fx·B/disp; non-finite or
/// non-positive disparity is invalid (raw value NaN, mapped to invalid later).
pub fn depth_from_disparity(disparity: &[f32], fx: f64, baseline: f64) -> Vec<f32> {
    disparity.iter().map(|&d| if d.is_finite() && d > 0.0 { (fx * baseline / f64::from(d)) as f32 } else { f32::NAN }).collect()
}

/// Depth from RAMDepth's quarter-resolution PNG (disparity × 256):
/// fx·B/max(disp, 2), sky (disp ≤ 1) invalid (NaN, mapped to invalid later).
pub fn depth_from_png_disparity(raw: &[u16], fx: f64, baseline: f64) -> Vec<f32> {
    raw.iter()
        .map(|&r| {
            let d = f32::from(r) / 256.0;
            if d <= SKY_DISPARITY {
                f32::NAN
            } else {
                (fx * baseline / f64::from(d.max(MIN_PNG_DISPARITY))) as f32
            }
        })
        .collect()
}

/// Disparity encoding of the quarter-resolution PNG: round(disp · 256).
pub fn encode_png_disparity(disparity: f32) -> u16 {
    (disparity * 256.0).round().clamp(0.0, 65535.0) as u16
}

/// The stereo protocol's depth → disparity (used on prediction and ground
/// truth alike): fx·B/max(d, 0.1) for d > 0, else 0.
pub fn stereo_disparity(depth: f32, fx: f64, baseline: f64) -> f32 {
    if depth > 0.0 {
        (fx * baseline / f64::from(depth.max(MIN_METRIC_DEPTH))) as f32
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_file_round_trip() {
        let cam = UnrealCamera {
            intrinsic: [[1920.0, 0.0, 1920.0], [0.0, 1920.0, 1080.0], [0.0, 0.0, 1.0]],
            extrinsic: [[1.0, 0.0, 0.0, -0.3], [0.0, 0.8, -0.6, 2.5], [0.0, 0.6, 0.8, 7.0], [0.0, 0.0, 0.0, 1.0]],
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("00000.txt");
        write_unreal_camera(&p, &cam).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap().lines().count(), 2);
        assert_eq!(read_unreal_camera(&p).unwrap(), cam);
    }

    #[test]
    fn malformed_camera_files_name_the_line() {
        let p = Path::new("/u/Extrinsics0/00001.txt");
        let msg = parse_unreal_camera("1 0 0 0 1 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1\n", p).unwrap_err().to_string();
        assert!(msg.starts_with("/u/Extrinsics0/00001.txt:2:") && msg.contains("11 values"), "{msg}");
        assert!(parse_unreal_camera("1 0 0 0 1 0 0 0 1\n", p).unwrap_err().to_string().contains("1 lines, expected 2"));
    }

    #[test]
    fn disparity_to_depth_both_encodings() {
        let d = depth_from_disparity(&[10.0, 0.0, f32::INFINITY, -1.0], 500.0, 0.2);
        assert_eq!(d[0], 10.0);
        assert!(d[1..].iter().all(|v| v.is_nan()));
        let raw = [encode_png_disparity(10.0), encode_png_disparity(1.5), encode_png_disparity(1.0), 0];
        let q = depth_from_png_disparity(&raw, 500.0, 0.2);
        assert_eq!(q[0], 10.0);
        assert_eq!(q[1], 50.0, "disparity 1.5 clamps to 2");
        assert!(q[2].is_nan() && q[3].is_nan(), "disp ≤ 1 is sky");
        assert_eq!(encode_png_disparity(3.0 + 1.0 / 256.0), 769);
    }

    #[test]
    fn baseline_and_stereo_metric() {
        let mut l = crate::geometry::IDENTITY4;
        let mut r = crate::geometry::IDENTITY4;
        l[0][3] = 0.1;
        r[0][3] = -0.4;
        assert!((baseline(&l, &r) - 0.5).abs() < 1e-12);
        assert_eq!(stereo_disparity(5.0, 100.0, 0.5), 10.0);
        assert_eq!(stereo_disparity(0.05, 100.0, 0.5), 500.0);
        assert_eq!(stereo_disparity(0.0, 100.0, 0.5), 0.0);
    }

    #[test]
    fn non_finite_and_degenerate_cameras_name_the_line() {
        let p = Path::new("/u/Extrinsics0/00001.txt");
        let rt = "1 0 0 0 0 1 0 0 0 0 1 0";
        let msg = parse_unreal_camera("1920 0 960 0 1920 540 0 0 1\n1 0 0 NaN 0 1 0 0 0 0 1 0\n", p).unwrap_err().to_string();
        assert!(msg.starts_with("/u/Extrinsics0/00001.txt:2:") && msg.contains("not a finite number"), "{msg}");
        let msg = parse_unreal_camera(&format!("1920 0 960 0 inf 540 0 0 1\n{rt}\n"), p).unwrap_err().to_string();
        assert!(msg.starts_with("/u/Extrinsics0/00001.txt:1:") && msg.contains("not a finite number"), "{msg}");
        let msg = parse_unreal_camera(&format!("0 0 960 0 1920 540 0 0 1\n{rt}\n"), p).unwrap_err().to_string();
        assert!(msg.starts_with("/u/Extrinsics0/00001.txt:1:") && msg.contains("focal length") && msg.contains("fx"), "{msg}");
    }
}
