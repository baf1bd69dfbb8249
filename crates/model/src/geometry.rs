//! Projection of the current depth into a source view (docs/model.md, iteration step 1).
//!
//! Intrinsics and poses are inputs without gradients, so the per-source
//! constants (R·K₀⁻¹ rays, t, K_i at 1/8) are computed once per forward on the
//! host in f64; each iteration is then a handful of element-wise tensor ops.

use crate::precision::Part;
use burn::tensor::{Device, Tensor, TensorData};

/// Depth below which a point counts as behind (or on) the source camera.
pub const MIN_DEPTH: f32 = 1e-6;
/// Coordinate given to invalid projections: far outside any grid, so the
/// bilinear lookup reads zeros there.
pub const INVALID_COORD: f32 = -1e4;
/// Downsampling factor of the encoders.
pub const SCALE: usize = 8;

/// Constants of the projection into one source view, for a batch.
#[derive(Clone, Debug)]
pub struct SourceGeometry {
    /// R·K₀⁻¹·[u, v, 1]ᵀ for each pixel of the 1/8 grid: `[B, 3, h·w]`.
    pub rays: Tensor<3>,
    /// t of T_src_from_ref: `[B, 3, 1]`.
    pub translation: Tensor<3>,
    /// K_i at 1/8 resolution: `[B, 3, 3]`.
    pub intrinsics: Tensor<3>,
    pub height: usize,
    pub width: usize,
}

/// A 3×3 matrix inverse (intrinsics are always well conditioned).
fn inverse3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c = |r0: usize, c0: usize, r1: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    let det = m[0][0] * c(1, 1, 2, 2) - m[0][1] * c(1, 0, 2, 2) + m[0][2] * c(1, 0, 2, 1);
    let adj = [[c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)], [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)], [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)]];
    adj.map(|row| row.map(|v| v / det))
}

fn host(t: &Tensor<4>) -> Vec<f64> {
    t.try_to_vec_as::<f32>().expect("f32 data").into_iter().map(f64::from).collect()
}

/// K at input resolution → K at 1/`scale` (first two rows divided, no
/// half-pixel shift).
fn scaled_k(k: &[f64], scale: f64) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            m[r][c] = k[3 * r + c] / if r < 2 { scale } else { 1.0 };
        }
    }
    m
}

/// Per-source projection constants for the 1/8 grid of size `h × w`.
///
/// `intrinsics`: `[B, N+1, 3, 3]` at input resolution, index 0 the reference;
/// `poses`: `[B, N, 4, 4]` T_src_from_ref.
pub fn source_geometries(intrinsics: &Tensor<4>, poses: &Tensor<4>, h: usize, w: usize) -> Vec<SourceGeometry> {
    let [b, views, _, _] = intrinsics.dims();
    let [bp, n, _, _] = poses.dims();
    assert_eq!(b, bp, "intrinsics and poses disagree on the batch size");
    assert_eq!(views, n + 1, "intrinsics must hold N+1 = {} matrices, found {views}", n + 1);
    geometries(&host(intrinsics), &host(poses), [b, n], h, w, &intrinsics.device())
}

/// [`source_geometries`] from host copies of the intrinsics and poses
/// (row-major `[B, N+1, 3, 3]` and `[B, N, 4, 4]`, `[B, N]` = `items`):
/// nothing is read from the device.
pub fn source_geometries_host(intrinsics: &[f32], poses: &[f32], items: [usize; 2], h: usize, w: usize, device: &Device) -> Vec<SourceGeometry> {
    let [b, n] = items;
    assert_eq!(intrinsics.len(), b * (n + 1) * 9, "intrinsics must hold B·(N+1) 3×3 matrices");
    assert_eq!(poses.len(), b * n * 16, "poses must hold B·N 4×4 matrices");
    let f64s = |v: &[f32]| v.iter().copied().map(f64::from).collect::<Vec<f64>>();
    geometries(&f64s(intrinsics), &f64s(poses), items, h, w, device)
}

fn geometries(ks: &[f64], ps: &[f64], [b, n]: [usize; 2], h: usize, w: usize, device: &Device) -> Vec<SourceGeometry> {
    let views = n + 1;
    let scale = SCALE as f64;
    (0..n)
        .map(|i| {
            let (mut rays, mut trans, mut kmat) = (vec![0f32; b * 3 * h * w], vec![0f32; b * 3], vec![0f32; b * 9]);
            for bi in 0..b {
                let k0inv = inverse3(scaled_k(&ks[(bi * views) * 9..][..9], scale));
                let ki = scaled_k(&ks[(bi * views + 1 + i) * 9..][..9], scale);
                let t = &ps[(bi * n + i) * 16..][..16];
                // M = R · K₀⁻¹
                let mut m = [[0.0; 3]; 3];
                for r in 0..3 {
                    for c in 0..3 {
                        m[r][c] = (0..3).map(|j| t[4 * r + j] * k0inv[j][c]).sum();
                    }
                    trans[bi * 3 + r] = t[4 * r + 3] as f32;
                    for c in 0..3 {
                        kmat[bi * 9 + 3 * r + c] = ki[r][c] as f32;
                    }
                }
                for v in 0..h {
                    for u in 0..w {
                        let p = v * w + u;
                        for r in 0..3 {
                            let val = m[r][0] * u as f64 + m[r][1] * v as f64 + m[r][2];
                            rays[(bi * 3 + r) * h * w + p] = val as f32;
                        }
                    }
                }
            }
            // Geometry stays in f32 whatever the run's precision: pixel
            // coordinates and flat indices need more than 16-bit mantissas.
            SourceGeometry {
                rays: Part::Geometry.cast(Tensor::<3>::from_data(TensorData::new(rays, [b, 3, h * w]), device)),
                translation: Part::Geometry.cast(Tensor::<3>::from_data(TensorData::new(trans, [b, 3, 1]), device)),
                intrinsics: Part::Geometry.cast(Tensor::<3>::from_data(TensorData::new(kmat, [b, 3, 3]), device)),
                height: h,
                width: w,
            }
        })
        .collect()
}

/// Projects the 1/8 depth `[B, 1, h, w]` into a source: pixel coordinates
/// `[B, h, w, 2]` (x = column, y = row), [`INVALID_COORD`] where the point
/// is not in front of the source camera.
pub fn project(depth: Tensor<4>, g: &SourceGeometry) -> Tensor<4> {
    let [b, _, h, w] = depth.dims();
    let depth = Part::Geometry.cast(depth);
    // Y = D · R K₀⁻¹ [u, v, 1]ᵀ + t
    let y = depth.reshape([b, 1, h * w]) * g.rays.clone() + g.translation.clone();
    let p = g.intrinsics.clone().matmul(y.clone());
    let z = y.slice_dim(1, 2..3);
    let valid = z.clone().greater_elem(MIN_DEPTH);
    let z_safe = z.mask_fill(valid.clone().bool_not(), 1.0);
    let uv = p.slice_dim(1, 0..2) / z_safe;
    let uv = uv.mask_fill(valid.bool_not().expand([b, 2, h * w]), INVALID_COORD);
    uv.reshape([b, 2, h, w]).permute([0, 2, 3, 1])
}
