//! The pinhole camera of the whole workspace: intrinsics in pixels,
//! world-to-camera extrinsics and the image size, with the helpers that
//! build one ([`pinhole`], [`look_at`]). The formats, the scene reader, the
//! view selection, fusion and the synthetic renderer (`ramdepth-synth`,
//! whose rigs place these cameras) all speak it.

use crate::geometry::{cross, invert3, invert_rigid, normalise, Mat3, Mat4};

type V3 = [f64; 3];

/// A pinhole camera (pixel centres at integer coordinates, see
/// [`crate::geometry`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Intrinsics in pixels.
    pub k: Mat3,
    /// World-to-camera.
    pub e: Mat4,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
}

impl Camera {
    /// Camera centre in world coordinates.
    pub fn centre(&self) -> V3 {
        let inv = invert_rigid(&self.e);
        [inv[0][3], inv[1][3], inv[2][3]]
    }

    /// World direction of the ray through pixel (u, v), scaled so that its
    /// camera-frame z is 1 (the ray parameter is then the depth).
    pub fn ray(&self, k_inv: &Mat3, u: f64, v: f64) -> V3 {
        let d = [k_inv[0][0] * u + k_inv[0][1] * v + k_inv[0][2], k_inv[1][0] * u + k_inv[1][1] * v + k_inv[1][2], 1.0];
        // Rᵀ·d
        std::array::from_fn(|i| self.e[0][i] * d[0] + self.e[1][i] * d[1] + self.e[2][i] * d[2])
    }

    /// K⁻¹.
    pub fn k_inv(&self) -> Mat3 {
        invert3(&self.k).expect("camera intrinsics are invertible")
    }

    /// The same camera with the world scaled by `s` (translation × s).
    pub fn scaled(&self, s: f64) -> Camera {
        let mut e = self.e;
        for row in e.iter_mut().take(3) {
            row[3] *= s;
        }
        Camera { e, ..self.clone() }
    }

    /// The same camera for an image `f` times smaller (K rows 0–1 / f).
    pub fn downscaled(&self, f: usize) -> Camera {
        Camera { k: crate::geometry::scale_intrinsics(&self.k, 1.0 / f as f64, 1.0 / f as f64), width: self.width / f, height: self.height / f, ..self.clone() }
    }
}

/// K with a horizontal field of view (degrees) and principal point offset.
pub fn pinhole(width: usize, height: usize, hfov_deg: f64, offset: (f64, f64)) -> Mat3 {
    let f = width as f64 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
    [[f, 0.0, width as f64 / 2.0 + offset.0], [0.0, f, height as f64 / 2.0 + offset.1], [0.0, 0.0, 1.0]]
}

/// World-to-camera extrinsics of a camera at `centre` looking at `target`,
/// world z up, rolled by `roll` radians about its optical axis.
pub fn look_at(centre: V3, target: V3, roll: f64) -> Mat4 {
    let z = normalise([target[0] - centre[0], target[1] - centre[1], target[2] - centre[2]]);
    let down = [0.0, 0.0, -1.0];
    // Camera x (right) = down × forward; y (down) = forward × right.
    let x0 = normalise(cross(down, z));
    let y0 = cross(z, x0);
    let (s, c) = roll.sin_cos();
    let x = std::array::from_fn::<f64, 3, _>(|i| c * x0[i] + s * y0[i]);
    let y = std::array::from_fn::<f64, 3, _>(|i| -s * x0[i] + c * y0[i]);
    let mut e = crate::geometry::IDENTITY4;
    for (r, axis) in [x, y, z].iter().enumerate() {
        e[r][..3].copy_from_slice(axis);
        e[r][3] = -(axis[0] * centre[0] + axis[1] * centre[1] + axis[2] * centre[2]);
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project, transform_point};

    #[test]
    fn look_at_puts_the_target_at_the_principal_point_upright() {
        let k = pinhole(160, 128, 60.0, (0.0, 0.0));
        let e = look_at([3.0, -2.0, 1.0], [0.0, 0.0, 0.0], 0.0);
        let (u, v) = project(&k, transform_point(&e, [0.0, 0.0, 0.0])).unwrap();
        assert!((u - 80.0).abs() < 1e-9 && (v - 64.0).abs() < 1e-9);
        // A point above the target (world +z) is higher in the image (smaller v).
        let (_, v_up) = project(&k, transform_point(&e, [0.0, 0.0, 0.5])).unwrap();
        assert!(v_up < 64.0);
        let cam = Camera { k, e, width: 160, height: 128 };
        let c = cam.centre();
        assert!((c[0] - 3.0).abs() < 1e-12 && (c[1] + 2.0).abs() < 1e-12 && (c[2] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rays_have_unit_camera_depth() {
        let cam = Camera { k: pinhole(40, 30, 70.0, (0.5, -1.0)), e: look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 0.2), width: 40, height: 30 };
        let d = cam.ray(&cam.k_inv(), 7.0, 21.0);
        let c = cam.centre();
        let p = transform_point(&cam.e, [c[0] + 2.5 * d[0], c[1] + 2.5 * d[1], c[2] + 2.5 * d[2]]);
        assert!((p[2] - 2.5).abs() < 1e-12);
        let (u, v) = project(&cam.k, p).unwrap();
        assert!((u - 7.0).abs() < 1e-9 && (v - 21.0).abs() < 1e-9);
    }
}
