//! Small camera-geometry helpers on plain arrays (the sample's storage type),
//! backed by nalgebra.
//!
//! Conventions of the whole crate: intrinsics K are in pixels of the image
//! they belong to, `u` = column, `v` = row, and the centre of pixel
//! (column c, row r) is at (u, v) = (c, r), as in the MVSNet family and
//! RAMDepth's own code. Resizing by a factor s therefore multiplies rows 0–1
//! of K by s exactly. Extrinsics are world-to-camera, camera axes x right,
//! y down, z forward.

use nalgebra::{Matrix3, Matrix4, Vector3};

/// 3×3 intrinsics, row-major.
pub type Mat3 = [[f64; 3]; 3];
/// 4×4 rigid transform, row-major.
pub type Mat4 = [[f64; 4]; 4];

/// The 4×4 identity.
pub const IDENTITY4: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// Array → nalgebra.
pub fn to_na4(m: &Mat4) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| m[r][c])
}

/// nalgebra → array.
pub fn from_na4(m: &Matrix4<f64>) -> Mat4 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Array → nalgebra.
pub fn to_na3(m: &Mat3) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| m[r][c])
}

/// nalgebra → array.
pub fn from_na3(m: &Matrix3<f64>) -> Mat3 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// a · b.
pub fn mul4(a: &Mat4, b: &Mat4) -> Mat4 {
    from_na4(&(to_na4(a) * to_na4(b)))
}

/// Inverse of a rigid transform [R|t]: [Rᵀ | −Rᵀt]. Exact for rotations, and
/// better conditioned than a general inverse.
pub fn invert_rigid(m: &Mat4) -> Mat4 {
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let t = Vector3::new(m[0][3], m[1][3], m[2][3]);
    let rt = r.transpose();
    let ti = -(rt * t);
    let mut out = IDENTITY4;
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = rt[(i, j)];
        }
        out[i][3] = ti[i];
    }
    out
}

/// T_src_from_ref = E_src · E_ref⁻¹ for world-to-camera extrinsics.
pub fn relative_pose(e_ref: &Mat4, e_src: &Mat4) -> Mat4 {
    mul4(e_src, &invert_rigid(e_ref))
}

/// Scales the first two rows of K (a resize by `sx` horizontally and `sy`
/// vertically under the pixel-centre convention of this crate).
pub fn scale_intrinsics(k: &Mat3, sx: f64, sy: f64) -> Mat3 {
    let mut out = *k;
    for c in 0..3 {
        out[0][c] *= sx;
        out[1][c] *= sy;
    }
    out
}

/// K of an image cropped at column `x0`, row `y0`.
pub fn crop_intrinsics(k: &Mat3, x0: f64, y0: f64) -> Mat3 {
    let mut out = *k;
    out[0][2] -= x0;
    out[1][2] -= y0;
    out
}

/// Applies a 4×4 transform to a 3D point.
pub fn transform_point(m: &Mat4, p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
}

/// `v` scaled to unit length.
pub fn normalise(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|x| x / n)
}

/// The cross product a × b.
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The camera-frame point of pixel (u, v) at depth z: z · K⁻¹ [u, v, 1]ᵀ
/// (K has zero skew in every dataset here, but the general inverse is used).
pub fn backproject(k_inv: &Mat3, u: f64, v: f64, z: f64) -> [f64; 3] {
    std::array::from_fn(|r| z * (k_inv[r][0] * u + k_inv[r][1] * v + k_inv[r][2]))
}

/// K⁻¹, or `None` for a singular K.
pub fn invert3(k: &Mat3) -> Option<Mat3> {
    to_na3(k).try_inverse().map(|m| from_na3(&m))
}

/// Pixel coordinates of a camera-frame point, `None` behind the camera.
pub fn project(k: &Mat3, p: [f64; 3]) -> Option<(f64, f64)> {
    if p[2] <= 1e-12 {
        return None;
    }
    let x = k[0][0] * p[0] + k[0][1] * p[1] + k[0][2] * p[2];
    let y = k[1][0] * p[0] + k[1][1] * p[1] + k[1][2] * p[2];
    Some((x / p[2], y / p[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot_z(a: f64) -> Mat4 {
        let (s, c) = a.sin_cos();
        [[c, -s, 0.0, 1.0], [s, c, 0.0, -2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]]
    }

    #[test]
    fn rigid_inverse_is_inverse() {
        let m = rot_z(0.7);
        let p = mul4(&m, &invert_rigid(&m));
        for (r, row) in p.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!((v - IDENTITY4[r][c]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn relative_pose_maps_reference_points_to_source() {
        let (e_ref, e_src) = (rot_z(0.3), rot_z(-1.1));
        let world = [0.3, -0.2, 5.0];
        let in_ref = transform_point(&e_ref, world);
        let in_src = transform_point(&e_src, world);
        let via = transform_point(&relative_pose(&e_ref, &e_src), in_ref);
        for i in 0..3 {
            assert!((via[i] - in_src[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn projection_inverts_backprojection() {
        let k = [[100.0, 0.0, 40.0], [0.0, 90.0, 30.0], [0.0, 0.0, 1.0]];
        let p = backproject(&invert3(&k).unwrap(), 12.0, 7.0, 3.5);
        let (u, v) = project(&k, p).unwrap();
        assert!((u - 12.0).abs() < 1e-9 && (v - 7.0).abs() < 1e-9 && (p[2] - 3.5).abs() < 1e-12);
        assert!(project(&k, [0.0, 0.0, -1.0]).is_none());
    }
}
