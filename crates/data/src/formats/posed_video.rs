//! A posed video folder, as ScanNet exports for DeepVideoMVS and SimpleRecon
//! read them:
//!
//! ```text
//! <scene>/images/000000.png ...   frames, sorted by name (PNG or JPEG; without images/, the folder's own images)
//! <scene>/K.txt                   3×3 intrinsics, 3 lines of 3 whitespace-separated numbers
//! <scene>/poses.txt               camera-to-world, one row-major 4×4 per line (16 numbers), frame i ↔ line i
//! <scene>/depth/000000.png ...    optional: 16-bit PNG, millimetres, 0 = no depth, same stem as its frame
//! ```
//!
//! K is in OpenCV's pixel convention (pixel centres at integers), which is
//! this crate's; camera axes are OpenCV's (x right, y down, z forward).
//! ScanNet writes `-inf` poses where tracking was lost: such frames are left
//! out. Blank lines of poses.txt are skipped; every other line is one pose.

use std::path::Path;

use crate::error::{DataError, Result};
use crate::formats::transforms_json::check_rotation;
use crate::geometry::{Mat3, Mat4};

/// The intrinsics file.
pub const K_TXT: &str = "K.txt";
/// The poses file.
pub const POSES_TXT: &str = "poses.txt";
/// Depth in millimetres.
pub const DEPTH_UNIT: f64 = 1e-3;

/// The numbers of a line, or the token that is not one.
fn numbers(line: &str) -> std::result::Result<Vec<f64>, &str> {
    line.split_whitespace().map(|t| t.parse::<f64>().map_err(|_| t)).collect()
}

/// Parses K.txt; `path` names the file in errors.
pub fn parse_k_txt(text: &str, path: &Path) -> Result<Mat3> {
    let mut rows = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if raw.trim().is_empty() || raw.trim_start().starts_with('#') {
            continue;
        }
        if rows.len() == 3 {
            return Err(DataError::parse(path, line, "expected 3 lines of 3 numbers (a 3×3 K), found a fourth line"));
        }
        let row = numbers(raw).map_err(|t| DataError::parse(path, line, format!("`{t}` is not a number")))?;
        if row.len() != 3 {
            let hint = if row.len() == 4 { " (a 4×4 intrinsic matrix? keep its top-left 3×3)" } else { "" };
            return Err(DataError::parse(path, line, format!("expected 3 numbers (a row of the 3×3 K), found {}{hint}", row.len())));
        }
        if let Some(x) = row.iter().find(|x| !x.is_finite()) {
            return Err(DataError::parse(path, line, format!("{x} is not a finite number")));
        }
        rows.push((line, [row[0], row[1], row[2]]));
    }
    if rows.len() != 3 {
        return Err(DataError::parse(path, text.lines().count().max(1), format!("expected 3 lines of 3 numbers (a 3×3 K), found {} line(s)", rows.len())));
    }
    let k = [rows[0].1, rows[1].1, rows[2].1];
    let (line0, line1, line2) = (rows[0].0, rows[1].0, rows[2].0);
    if [k[2][0], k[2][1], k[2][2] - 1.0].iter().any(|x| x.abs() > 1e-9) {
        return Err(DataError::parse(path, line2, format!("the last row of K must be 0 0 1, found {:?}", k[2])));
    }
    if k[1][0] != 0.0 {
        return Err(DataError::parse(path, line1, format!("K[1][0] must be 0, found {}", k[1][0])));
    }
    if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
        return Err(DataError::parse(path, line0, format!("focal lengths must be positive, found fx = {}, fy = {}", k[0][0], k[1][1])));
    }
    if k[0][1].abs() > 1e-9 * k[0][0] {
        return Err(DataError::parse(path, line0, format!("a skew of {} is not supported (K[0][1] must be 0)", k[0][1])));
    }
    Ok(k)
}

/// Parses poses.txt: one camera-to-world pose per non-blank line, `None`
/// where the line holds non-finite numbers (ScanNet's lost tracking).
pub fn parse_poses_txt(text: &str, path: &Path) -> Result<Vec<Option<Mat4>>> {
    let mut poses = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let v = numbers(raw).map_err(|t| DataError::parse(path, line, format!("`{t}` is not a number")))?;
        if v.len() != 16 {
            return Err(DataError::parse(path, line, format!("expected 16 numbers (a row-major 4×4 camera-to-world pose), found {}", v.len())));
        }
        if v.iter().any(|x| !x.is_finite()) {
            poses.push(None);
            continue;
        }
        let m: Mat4 = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
        if [m[3][0], m[3][1], m[3][2], m[3][3] - 1.0].iter().any(|x| x.abs() > 1e-6) {
            return Err(DataError::parse(path, line, format!("the last row of the pose must be 0 0 0 1, found {:?}", m[3])));
        }
        check_rotation(&m).map_err(|why| DataError::parse(path, line, why))?;
        poses.push(Some(m));
    }
    if poses.is_empty() {
        return Err(DataError::format(path, "no pose listed"));
    }
    Ok(poses)
}

/// K.txt text of `k`, as numpy's `savetxt` writes it.
pub fn format_k_txt(k: &Mat3) -> String {
    k.iter().map(|r| format!("{:.18e} {:.18e} {:.18e}\n", r[0], r[1], r[2])).collect()
}

/// poses.txt text of camera-to-world poses, one line each.
pub fn format_poses_txt(poses: &[Mat4]) -> String {
    poses.iter().map(|m| m.iter().flatten().map(|x| format!("{x:.17e}")).collect::<Vec<_>>().join(" ") + "\n").collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("/scene/K.txt")
    }

    #[test]
    fn k_reads_numpy_savetxt_and_refuses_what_it_cannot_use() {
        let k = [[495.5, 0.0, 269.5], [0.0, 495.4, 169.2], [0.0, 0.0, 1.0]];
        assert_eq!(parse_k_txt(&format_k_txt(&k), p()).unwrap(), k);
        assert_eq!(parse_k_txt("\n10 0 5\n0 11 4\n\n0 0 1\n", p()).unwrap(), [[10.0, 0.0, 5.0], [0.0, 11.0, 4.0], [0.0, 0.0, 1.0]]);
        let cases = [
            ("10 0 5\n0 11 4\n", "K.txt:2: expected 3 lines of 3 numbers (a 3×3 K), found 2"),
            ("10 0 5 0\n0 11 4 0\n0 0 1 0\n0 0 0 1\n", "K.txt:1: expected 3 numbers (a row of the 3×3 K), found 4 (a 4×4"),
            ("10 0 5\n0 eleven 4\n0 0 1\n", "K.txt:2: `eleven` is not a number"),
            ("10 0 5\n0 11 4\n0 0 2\n", "K.txt:3: the last row of K must be 0 0 1"),
            ("10 0 5\n0 11 4\n0 0 1\n1 2 3\n", "K.txt:4: expected 3 lines of 3 numbers (a 3×3 K), found a fourth"),
            ("-10 0 5\n0 11 4\n0 0 1\n", "K.txt:1: focal lengths must be positive"),
            ("10 0.5 5\n0 11 4\n0 0 1\n", "K.txt:1: a skew of 0.5 is not supported"),
            ("10 0 nan\n0 11 4\n0 0 1\n", "K.txt:1: NaN is not a finite number"),
            ("", "K.txt:1: expected 3 lines"),
        ];
        for (text, expected) in cases {
            let msg = parse_k_txt(text, p()).unwrap_err().to_string();
            assert!(msg.contains(expected), "{text:?} → {msg}");
        }
    }

    #[test]
    fn poses_read_one_per_line_and_lost_tracking_is_none() {
        let a = [[0.0, -1.0, 0.0, 1.5], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.25], [0.0, 0.0, 0.0, 1.0]];
        let text = format_poses_txt(&[a, crate::geometry::IDENTITY4]);
        let lost = "-inf ".repeat(16);
        let poses = parse_poses_txt(&format!("{text}\n{lost}\n"), Path::new("poses.txt")).unwrap();
        assert_eq!(poses, vec![Some(a), Some(crate::geometry::IDENTITY4), None]);
        let q = Path::new("/scene/poses.txt");
        let ok = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
        let cases = [
            (format!("{ok}\n1 0 0 0 0 1 0 0 0 0 1 0\n"), "poses.txt:2: expected 16 numbers (a row-major 4×4 camera-to-world pose), found 12"),
            (format!("{ok}\n\n1 0 0 0 0 1 0 0 0 0 1 0 0 0 x 1\n"), "poses.txt:3: `x` is not a number"),
            ("2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1\n".to_string(), "poses.txt:1: the rotation part is not a rotation"),
            ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n".to_string(), "poses.txt:1: the last row of the pose must be 0 0 0 1"),
            ("\n\n".to_string(), "poses.txt: no pose listed"),
        ];
        for (text, expected) in cases {
            let msg = parse_poses_txt(&text, q).unwrap_err().to_string();
            assert!(msg.contains(expected), "{text:?} → {msg}");
        }
    }
}
