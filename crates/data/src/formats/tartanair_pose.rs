//! TartanAir `pose_left.txt`: one line per frame, `tx ty tz qx qy qz qw`,
//! camera-to-world with NED axes (x forward, y right, z down) for both the
//! world and the camera.
//!
//! To camera axes (x right, y down, z forward): with
//! T = [[0,1,0,0],[0,0,1,0],[1,0,0,0],[0,0,0,1]], P_cam = T·P·Tᵀ, and the
//! world-to-camera extrinsics are E = P_cam⁻¹.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::error::{read_text, write_bytes, DataError, Result};
use crate::geometry::{from_na4, invert_rigid, to_na4, Mat4};

/// NED → camera axes.
fn ned_to_cam() -> Matrix4<f64> {
    Matrix4::new(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
}

/// World-to-camera extrinsics (camera axes) of one pose line's values.
pub fn ned_pose_to_extrinsics(t: [f64; 3], q_xyzw: [f64; 4]) -> Mat4 {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]));
    let r = q.to_rotation_matrix();
    let mut p = Matrix4::identity();
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    p.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(t));
    let tm = ned_to_cam();
    let p_cam = tm * p * tm.transpose();
    invert_rigid(&from_na4(&p_cam))
}

/// The pose line values (t, q as xyzw) of world-to-camera extrinsics: the
/// inverse of [`ned_pose_to_extrinsics`].
pub fn extrinsics_to_ned_pose(e: &Mat4) -> ([f64; 3], [f64; 4]) {
    let tm = ned_to_cam();
    let p = tm.transpose() * to_na4(&invert_rigid(e)) * tm;
    let r: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into();
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    ([p[(0, 3)], p[(1, 3)], p[(2, 3)]], [q.i, q.j, q.k, q.w])
}

/// Reads a pose file: one world-to-camera matrix per frame.
pub fn read_tartanair_poses(path: &Path) -> Result<Vec<Mat4>> {
    parse_tartanair_poses(&read_text(path)?, path)
}

/// Parses pose-file text; `path` only names the file in errors.
pub fn parse_tartanair_poses(text: &str, path: &Path) -> Result<Vec<Mat4>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse::<f64>().map_err(|_| DataError::parse(path, i + 1, format!("`{t}` is not a number"))))
            .collect::<Result<_>>()?;
        if v.len() != 7 {
            return Err(DataError::parse(path, i + 1, format!("{} values, expected 7 (tx ty tz qx qy qz qw)", v.len())));
        }
        if !v[..3].iter().all(|x| x.is_finite()) {
            return Err(DataError::parse(path, i + 1, format!("non-finite translation (tx ty tz) {:?}", &v[..3])));
        }
        let q = [v[3], v[4], v[5], v[6]];
        if !q.iter().all(|x| x.is_finite()) {
            return Err(DataError::parse(path, i + 1, format!("non-finite quaternion (qx qy qz qw) {q:?}")));
        }
        // Scaled by the largest component first, so huge finite values do not
        // overflow the norm.
        let big = q.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let norm = if big > 0.0 { big * q.iter().map(|x| (x / big).powi(2)).sum::<f64>().sqrt() } else { 0.0 };
        // Negated so that a NaN norm is refused too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(norm > 1e-6) {
            return Err(DataError::parse(path, i + 1, format!("zero quaternion (qx qy qz qw) {q:?}: norm {norm}, expected about 1")));
        }
        let q = q.map(|x| x / big);
        out.push(ned_pose_to_extrinsics([v[0], v[1], v[2]], q));
    }
    Ok(out)
}

/// Writes a pose file from world-to-camera extrinsics.
pub fn write_tartanair_poses(path: &Path, extrinsics: &[Mat4]) -> Result<()> {
    let mut s = String::new();
    for e in extrinsics {
        let (t, q) = extrinsics_to_ned_pose(e);
        writeln!(s, "{} {} {} {} {} {} {}", t[0], t[1], t[2], q[0], q[1], q[2], q[3]).unwrap();
    }
    write_bytes(path, s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::transform_point;

    /// A NED world point in the loader's world frame (T applied to both
    /// frames: the world too is re-expressed with x = NED y, y = NED z,
    /// z = NED x).
    fn world(ned: [f64; 3]) -> [f64; 3] {
        [ned[1], ned[2], ned[0]]
    }

    #[test]
    fn identity_pose_maps_ned_forward_to_camera_z() {
        // A camera at the NED origin with identity orientation looks along
        // NED x; a point 5 m ahead, 1 m right and 2 m down is at camera
        // (x, y, z) = (1, 2, 5).
        let e = ned_pose_to_extrinsics([0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        let p = transform_point(&e, world([5.0, 1.0, 2.0]));
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[1] - 2.0).abs() < 1e-12 && (p[2] - 5.0).abs() < 1e-12, "{p:?}");
    }

    #[test]
    fn translated_and_yawed_pose() {
        // Camera 10 m north (NED x), yawed 90° to the east (rotation about
        // NED z, down). A point 3 m east of it is straight ahead.
        let h = std::f64::consts::FRAC_PI_4;
        let e = ned_pose_to_extrinsics([10.0, 0.0, 0.0], [0.0, 0.0, h.sin(), h.cos()]);
        let p = transform_point(&e, world([10.0, 3.0, 0.0]));
        assert!(p[0].abs() < 1e-12 && p[1].abs() < 1e-12 && (p[2] - 3.0).abs() < 1e-12, "{p:?}");
        // A point below it (NED +z) is down in the image (camera +y).
        let q = transform_point(&e, world([10.0, 3.0, 1.0]));
        assert!((q[1] - 1.0).abs() < 1e-12, "{q:?}");
    }

    #[test]
    fn writer_inverts_reader() {
        let e = ned_pose_to_extrinsics([1.5, -2.0, 0.25], [0.1, -0.3, 0.2, 0.9]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pose_left.txt");
        write_tartanair_poses(&path, &[e, e]).unwrap();
        let back = read_tartanair_poses(&path).unwrap();
        assert_eq!(back.len(), 2);
        for r in 0..4 {
            for c in 0..4 {
                assert!((back[1][r][c] - e[r][c]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn bad_lines_name_file_and_line() {
        let msg = parse_tartanair_poses("0 0 0 0 0 0 1\n1 2 3 0 0 1\n", Path::new("/t/pose_left.txt")).unwrap_err().to_string();
        assert!(msg.starts_with("/t/pose_left.txt:2:") && msg.contains("6 values"), "{msg}");
        assert!(parse_tartanair_poses("0 0 0 0 0 0 0\n", Path::new("p")).unwrap_err().to_string().contains("zero quaternion"));
    }

    #[test]
    fn non_finite_values_are_told_apart_from_zero_quaternions() {
        let p = Path::new("/t/pose_left.txt");
        let msg = parse_tartanair_poses("0 0 0 0 0 0 1\n0 0 0 NaN 0 0 1\n", p).unwrap_err().to_string();
        assert!(msg.starts_with("/t/pose_left.txt:2:") && msg.contains("non-finite quaternion") && !msg.contains("zero"), "{msg}");
        let msg = parse_tartanair_poses("0 0 0 0 inf 0 1\n", p).unwrap_err().to_string();
        assert!(msg.starts_with("/t/pose_left.txt:1:") && msg.contains("non-finite quaternion"), "{msg}");
        let msg = parse_tartanair_poses("\n1 nan 3 0 0 0 1\n", p).unwrap_err().to_string();
        assert!(msg.starts_with("/t/pose_left.txt:2:") && msg.contains("non-finite translation"), "{msg}");
        let msg = parse_tartanair_poses("0 0 0 0 0 0 0\n", p).unwrap_err().to_string();
        assert!(msg.contains("zero quaternion") && !msg.contains("non-finite"), "{msg}");
        // Huge but finite components are a valid rotation once normalised.
        let big = parse_tartanair_poses("0 0 0 0 0 1e300 1e300\n", p).unwrap()[0];
        let h = std::f64::consts::FRAC_PI_8 * 2.0;
        let want = ned_pose_to_extrinsics([0.0; 3], [0.0, 0.0, h.sin(), h.cos()]);
        assert!(big.iter().flatten().zip(want.iter().flatten()).all(|(a, b)| (a - b).abs() < 1e-12), "{big:?}");
    }
}
