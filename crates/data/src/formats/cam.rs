//! MVSNet cam files (`*_cam.txt`):
//!
//! ```text
//! extrinsic
//! e00 e01 e02 e03        4 rows of the world-to-camera E
//! ...
//!
//! intrinsic
//! k00 k01 k02            3 rows of K
//! ...
//!
//! depth_min depth_interval [depth_num [depth_max]]
//! ```
//!
//! Rows may end with spaces and blank lines may vary. A 2-value depth line is
//! ambiguous between (min, interval) (MVSNet's DTU files) and (min, max)
//! (PatchmatchNet's and RAMDepth's readers), hence [`TwoValueDepth`].

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{read_text, write_bytes, DataError, Result};
use crate::geometry::{Mat3, Mat4};

/// Meaning of a 2-value depth line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TwoValueDepth {
    /// (min, interval), max = min + interval · `planes` (MVSNet: 192 planes).
    MinInterval {
        /// Number of depth planes the interval is meant for.
        planes: f64,
    },
    /// (min, max).
    MinMax,
}

impl TwoValueDepth {
    /// MVSNet's reading of DTU files: (min, interval) with 192 planes.
    pub const MVSNET: TwoValueDepth = TwoValueDepth::MinInterval { planes: 192.0 };
}

/// The depth range of a cam file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthRange {
    /// Smallest depth (may be ≤ 0 in BlendedMVS).
    pub min: f64,
    /// Largest depth.
    pub max: f64,
    /// Plane spacing, where the file gives it.
    pub interval: Option<f64>,
    /// Number of planes, where the file gives it.
    pub planes: Option<f64>,
}

/// A parsed cam file.
#[derive(Clone, Debug, PartialEq)]
pub struct Cam {
    /// World-to-camera extrinsics.
    pub extrinsic: Mat4,
    /// Intrinsics, in pixels of the image the file was written for.
    pub intrinsic: Mat3,
    /// The depth line, if the file has one.
    pub depth: Option<DepthRange>,
}

/// Reads a cam file.
pub fn read_cam(path: &Path, two_value: TwoValueDepth) -> Result<Cam> {
    parse_cam(&read_text(path)?, path, two_value)
}

/// The values of a line; NaN and infinities are refused like text that is
/// no number (Rust's parser accepts `NaN` and `inf`).
fn numbers(line: &str, path: &Path, number: usize) -> Result<Vec<f64>> {
    line.split_whitespace()
        .map(|t| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(DataError::parse(path, number, format!("`{t}` is not a finite number"))),
        })
        .collect()
}

/// Consumes the line that must be the section keyword `word`.
fn expect_keyword<'a>(lines: &mut impl Iterator<Item = (usize, &'a str)>, word: &str, path: &Path, last: usize) -> Result<()> {
    match lines.next() {
        Some((_, l)) if l.eq_ignore_ascii_case(word) => Ok(()),
        Some((n, l)) => Err(DataError::parse(path, n, format!("expected `{word}`, found `{l}`"))),
        None => Err(DataError::parse(path, last, format!("missing `{word}` section"))),
    }
}

/// Consumes `count` rows of `width` numbers.
fn rows<'a>(
    lines: &mut impl Iterator<Item = (usize, &'a str)>,
    count: usize,
    width: usize,
    what: &str,
    path: &Path,
    last: usize,
) -> Result<Vec<(usize, Vec<f64>)>> {
    (0..count)
        .map(|r| {
            let (n, l) = lines.next().ok_or_else(|| DataError::parse(path, last, format!("{what} has {r} rows, expected {count}")))?;
            let v = numbers(l, path, n)?;
            if v.len() != width {
                return Err(DataError::parse(path, n, format!("{what} row {} has {} values, expected {width}", r + 1, v.len())));
            }
            Ok((n, v))
        })
        .collect()
}

/// Parses cam-file text; `path` only names the file in errors.
pub fn parse_cam(text: &str, path: &Path, two_value: TwoValueDepth) -> Result<Cam> {
    // Non-blank lines with their 1-based numbers.
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let last_line = text.lines().count();
    expect_keyword(&mut lines, "extrinsic", path, last_line)?;
    let e = rows(&mut lines, 4, 4, "extrinsic", path, last_line)?;
    expect_keyword(&mut lines, "intrinsic", path, last_line)?;
    let k = rows(&mut lines, 3, 3, "intrinsic", path, last_line)?;
    for (axis, (n, row)) in ["fx", "fy"].iter().zip(&k) {
        let f = row[if *axis == "fx" { 0 } else { 1 }];
        if f <= 0.0 {
            return Err(DataError::parse(path, *n, format!("intrinsic focal length {axis} is {f}, expected a positive number of pixels")));
        }
    }
    let depth = match lines.next() {
        None => None,
        Some((n, l)) => {
            let v = numbers(l, path, n)?;
            Some(match (v.len(), two_value) {
                (2, TwoValueDepth::MinInterval { planes }) => DepthRange { min: v[0], max: v[0] + v[1] * planes, interval: Some(v[1]), planes: None },
                (2, TwoValueDepth::MinMax) => DepthRange { min: v[0], max: v[1], interval: None, planes: None },
                (3, _) => DepthRange { min: v[0], max: v[0] + v[1] * v[2], interval: Some(v[1]), planes: Some(v[2]) },
                (4, _) => DepthRange { min: v[0], max: v[3], interval: Some(v[1]), planes: Some(v[2]) },
                (c, _) => return Err(DataError::parse(path, n, format!("depth line has {c} values, expected 2, 3 or 4"))),
            })
        }
    };
    if let Some((n, l)) = lines.next() {
        return Err(DataError::parse(path, n, format!("unexpected text after the depth line: `{l}`")));
    }
    Ok(Cam {
        extrinsic: std::array::from_fn(|r| std::array::from_fn(|c| e[r].1[c])),
        intrinsic: std::array::from_fn(|r| std::array::from_fn(|c| k[r].1[c])),
        depth,
    })
}

/// Depth line written by [`write_cam`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DepthLine {
    /// `min interval` (DTU).
    MinInterval(f64, f64),
    /// `min interval num max` (BlendedMVS).
    Full {
        /// Minimum.
        min: f64,
        /// Interval.
        interval: f64,
        /// Number of planes.
        planes: f64,
        /// Maximum.
        max: f64,
    },
}

/// Formats a cam file the way MVSNet's tools do (trailing space on rows).
pub fn format_cam(extrinsic: &Mat4, intrinsic: &Mat3, depth: DepthLine) -> String {
    let mut s = String::from("extrinsic\n");
    for row in extrinsic {
        for v in row {
            write!(s, "{v} ").unwrap();
        }
        s.push('\n');
    }
    s.push_str("\nintrinsic\n");
    for row in intrinsic {
        for v in row {
            write!(s, "{v} ").unwrap();
        }
        s.push('\n');
    }
    s.push('\n');
    match depth {
        DepthLine::MinInterval(min, interval) => writeln!(s, "{min} {interval}").unwrap(),
        DepthLine::Full { min, interval, planes, max } => writeln!(s, "{min} {interval} {planes} {max}").unwrap(),
    }
    s
}

/// Writes a cam file.
pub fn write_cam(path: &Path, extrinsic: &Mat4, intrinsic: &Mat3, depth: DepthLine) -> Result<()> {
    write_bytes(path, format_cam(extrinsic, intrinsic, depth).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    const E: Mat4 = [[0.5, -0.25, 0.1, 12.5], [0.0, 1.0, 0.0, -3.0], [0.125, 0.0, 0.75, 600.0], [0.0, 0.0, 0.0, 1.0]];
    const K: Mat3 = [[361.54, 0.0, 82.9], [0.0, 360.39, 66.38], [0.0, 0.0, 1.0]];

    fn p() -> &'static Path {
        Path::new("/cams/00000003_cam.txt")
    }

    #[test]
    fn round_trip_full_depth_line() {
        let text = format_cam(&E, &K, DepthLine::Full { min: 1.5, interval: 0.25, planes: 128.0, max: 33.5 });
        assert!(text.lines().nth(1).unwrap().ends_with(' '), "rows end with a space like MVSNet's files");
        let cam = parse_cam(&text, p(), TwoValueDepth::MVSNET).unwrap();
        assert_eq!(cam.extrinsic, E);
        assert_eq!(cam.intrinsic, K);
        assert_eq!(cam.depth, Some(DepthRange { min: 1.5, max: 33.5, interval: Some(0.25), planes: Some(128.0) }));
    }

    #[test]
    fn depth_lines_of_two_and_three_values() {
        let text = format_cam(&E, &K, DepthLine::MinInterval(425.0, 2.5));
        let mi = parse_cam(&text, p(), TwoValueDepth::MVSNET).unwrap().depth.unwrap();
        assert_eq!((mi.min, mi.max, mi.interval), (425.0, 425.0 + 2.5 * 192.0, Some(2.5)));
        let mm = parse_cam(&text, p(), TwoValueDepth::MinMax).unwrap().depth.unwrap();
        assert_eq!((mm.min, mm.max), (425.0, 2.5));
        let three = text.replace("425 2.5", "425 2.5 100");
        let d = parse_cam(&three, p(), TwoValueDepth::MinMax).unwrap().depth.unwrap();
        assert_eq!((d.min, d.max, d.planes), (425.0, 675.0, Some(100.0)));
    }

    #[test]
    fn blank_lines_crlf_and_missing_depth_line_are_tolerated() {
        let text = format_cam(&E, &K, DepthLine::MinInterval(1.0, 2.0)).replace('\n', "\r\n\r\n");
        assert_eq!(parse_cam(&text, p(), TwoValueDepth::MinMax).unwrap().intrinsic, K);
        let no_depth: String = format_cam(&E, &K, DepthLine::MinInterval(1.0, 2.0)).lines().take(10).map(|l| format!("{l}\n")).collect();
        assert_eq!(parse_cam(&no_depth, p(), TwoValueDepth::MinMax).unwrap().depth, None);
    }

    #[test]
    fn short_row_names_file_and_line() {
        let text = format_cam(&E, &K, DepthLine::MinInterval(1.0, 2.0)).replace("-3 ", "");
        let err = parse_cam(&text, p(), TwoValueDepth::MinMax).unwrap_err();
        match &err {
            DataError::Parse { line, .. } => assert_eq!(*line, 3),
            other => panic!("{other:?}"),
        }
        let msg = err.to_string();
        assert!(msg.starts_with("/cams/00000003_cam.txt:3:") && msg.contains("3 values, expected 4"), "{msg}");
    }

    #[test]
    fn other_malformations_name_the_line() {
        let good = format_cam(&E, &K, DepthLine::MinInterval(1.0, 2.0));
        let bad_number = good.replace("361.54", "36x");
        assert!(parse_cam(&bad_number, p(), TwoValueDepth::MinMax).unwrap_err().to_string().contains(":8: `36x`"));
        let bad_depth = good.replace("1 2\n", "1 2 3 4 5\n");
        assert!(parse_cam(&bad_depth, p(), TwoValueDepth::MinMax).unwrap_err().to_string().contains(":12: depth line has 5"));
        let no_intrinsic: String = good.lines().take(5).map(|l| format!("{l}\n")).collect();
        assert!(parse_cam(&no_intrinsic, p(), TwoValueDepth::MinMax).unwrap_err().to_string().contains("missing `intrinsic`"));
        assert!(parse_cam("intrinsic\n", p(), TwoValueDepth::MinMax).unwrap_err().to_string().contains(":1: expected `extrinsic`"));
    }

    #[test]
    fn non_finite_values_and_degenerate_focal_lengths_name_the_line() {
        let good = format_cam(&E, &K, DepthLine::MinInterval(1.0, 2.0));
        // Lines: extrinsic rows 2–5, intrinsic rows 8–10, the depth line 12.
        for (from, to, line) in [("-3 ", "NaN ", 3), ("-3 ", "inf ", 3), ("600 ", "-inf ", 4), ("361.54 ", "nan ", 8), ("1 2\n", "1 NaN\n", 12)] {
            let text = good.replacen(from, to, 1);
            let err = parse_cam(&text, p(), TwoValueDepth::MinMax).unwrap_err();
            let msg = err.to_string();
            assert!(matches!(err, DataError::Parse { .. }), "{err:?}");
            assert!(msg.starts_with(&format!("/cams/00000003_cam.txt:{line}:")) && msg.contains("not a finite number"), "{to}: {msg}");
        }
        for (from, to, what, line) in [("361.54 ", "0 ", "fx", 8), ("360.39 ", "-2 ", "fy", 9)] {
            let text = good.replacen(from, to, 1);
            let msg = parse_cam(&text, p(), TwoValueDepth::MinMax).unwrap_err().to_string();
            assert!(msg.starts_with(&format!("/cams/00000003_cam.txt:{line}:")) && msg.contains("focal length") && msg.contains(what), "{msg}");
        }
    }
}
