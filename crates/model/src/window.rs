//! The frame of the lookup window (docs/model.md, "Lookup window").
//!
//! The paper reads its (2r+1)² window, base grid plus learned offsets Θ, in
//! image axes around the projected pixel. The update then never sees the
//! pose, so it cannot tell in which direction along the epipolar line depth
//! grows; with sources on every side of the reference that direction
//! differs from sample to sample. The epipolar frame turns the window per
//! pixel so that its first axis is that direction, and spaces its samples
//! along it by a fixed relative depth change: the same window entry then
//! means "a little deeper" in every sample. It adds no parameter.

use crate::precision::Part;
use burn::serde::{Deserialize, Serialize};
use burn::tensor::{Tensor, TensorData};

use crate::geometry::{SourceGeometry, MIN_DEPTH};

/// Which frame the window's grid and offsets are expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(crate = "burn::serde", rename_all = "lowercase")]
pub enum Window {
    /// Image axes, one-pixel grid: the paper.
    #[default]
    Image,
    /// First axis along the epipolar line towards growing depth, second
    /// perpendicular to it.
    Epipolar,
}

impl std::str::FromStr for Window {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "image" => Ok(Self::Image),
            "epipolar" => Ok(Self::Epipolar),
            other => Err(format!("unknown window `{other}` (expected `image` or `epipolar`)")),
        }
    }
}

/// The along-axis spacing, in pixels of the 1/8 grid, is clamped to this
/// range: never below a tenth of a pixel (at depth 0 a relative change
/// moves nothing), never beyond the reach of a 9×9 window's neighbours.
pub const SPACING_RANGE: (f32, f32) = (0.1, 4.0);

/// Below this squared length of the (unnormalised) epipolar direction the
/// projection does not move with depth: zero baseline, or the pixel sits
/// at the epipole.
const DEGENERATE: f32 = 1e-12;

/// The per-pixel frame: the unit direction `along` `[B, 2, h, w]` (x, y) in
/// which the projection moves as depth grows, and the along-axis spacing
/// `[B, 1, h, w]` in pixels. Both are constants of an iteration (computed
/// from the detached depth), so no gradient flows through them.
#[derive(Clone, Debug)]
pub struct Frame {
    pub along: Tensor<4>,
    pub spacing: Tensor<4>,
}

/// The epipolar frame of `depth` `[B, 1, h, w]` in the source of `g`.
///
/// With Y = D·a' + t (a' = R K₀⁻¹ p̃), a = K_i a', b = K_i t and
/// w = D a_z + b_z, the projection is π(D) = (D a_xy + b_xy) / w and
/// dπ/dD = (a_xy b_z − b_xy a_z) / w²: its direction does not depend on D.
/// The spacing is one pixel (`relative_step = None`) or the pixel shift of
/// a relative depth change ρ, ρ·|D|·|dπ/dD|, within [`SPACING_RANGE`].
///
/// Degenerate pixels get the image axes and a one-pixel spacing: where the
/// projection does not move with depth (zero baseline, the epipole) any
/// frame is as good, and where the point lies behind the source camera the
/// projection is invalid and the lookup reads zeros whatever the frame.
pub fn epipolar_frame(depth: Tensor<4>, g: &SourceGeometry, relative_step: Option<f64>) -> Frame {
    let [b, _, h, w] = depth.dims();
    let n = h * w;
    let depth = Part::Geometry.cast(depth.detach()).reshape([b, 1, n]);
    let a = g.intrinsics.clone().matmul(g.rays.clone());
    let t = g.intrinsics.clone().matmul(g.translation.clone());
    let row = |m: &Tensor<3>, i: usize| m.clone().slice_dim(1, i..i + 1);
    let (ax, ay, az) = (row(&a, 0), row(&a, 1), row(&a, 2));
    let (tx, ty, tz) = (row(&t, 0), row(&t, 1), row(&t, 2));
    let vx = ax * tz.clone() - tx * az.clone();
    let vy = ay * tz.clone() - ty * az.clone();
    let length2 = vx.clone().powi_scalar(2) + vy.clone().powi_scalar(2);
    let depth_in_source = depth.clone() * az + tz;
    let ok = length2.clone().greater_elem(DEGENERATE).bool_and(depth_in_source.clone().greater_elem(MIN_DEPTH));
    let not_ok = ok.bool_not();
    let length = length2.mask_fill(not_ok.clone(), 1.0).sqrt();
    let ex = (vx / length.clone()).mask_fill(not_ok.clone(), 1.0);
    let ey = (vy / length.clone()).mask_fill(not_ok.clone(), 0.0);
    let spacing = match relative_step {
        None => ex.ones_like(),
        Some(rho) => {
            let w2 = depth_in_source.mask_fill(not_ok.clone(), 1.0).powi_scalar(2);
            let shift = depth.abs() * length / w2 * rho as f32;
            shift.clamp(SPACING_RANGE.0, SPACING_RANGE.1).mask_fill(not_ok, 1.0)
        }
    };
    let along = Tensor::cat(vec![ex, ey], 1).reshape([b, 2, h, w]);
    Frame { along, spacing: spacing.reshape([b, 1, h, w]) }
}

impl Frame {
    /// The image-axis offsets `[B, 2Z, h, w]` (channel 2z = x, 2z+1 = y,
    /// as the lookup takes them on top of its base grid g_z) that put window
    /// sample z at s·(g_z,x + Θ_z,x)·e + (g_z,y + Θ_z,y)·e⊥ from the
    /// projection, e⊥ = (−e_y, e_x): the grid and the learned offsets
    /// `learned` (or none) read in this frame, in f32.
    pub fn offsets(&self, learned: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let [b, _, h, w] = self.along.dims();
        let k = 2 * radius + 1;
        let z = k * k;
        let device = self.along.device();
        // Made on the device, whose float type may be bf16: cast to the frame's.
        let grid =
            |f: &dyn Fn(usize) -> f32| Part::Geometry.cast(Tensor::<4>::from_data(TensorData::new((0..z).map(f).collect::<Vec<f32>>(), [1, z, 1, 1]), &device));
        let r = radius as f32;
        let gx = grid(&|i| (i % k) as f32 - r);
        let gy = grid(&|i| (i / k) as f32 - r);
        let (theta_x, theta_y) = match learned {
            Some(o) => {
                let o = Part::Geometry.cast(o).reshape([b, z, 2, h, w]);
                (o.clone().slice_dim(2, 0..1).reshape([b, z, h, w]), o.slice_dim(2, 1..2).reshape([b, z, h, w]))
            }
            None => {
                let zeros = Part::Geometry.cast(Tensor::<4>::zeros([b, z, h, w], &device));
                (zeros.clone(), zeros)
            }
        };
        let ex = self.along.clone().slice_dim(1, 0..1);
        let ey = self.along.clone().slice_dim(1, 1..2);
        let a = (theta_x + gx.clone()) * self.spacing.clone();
        let p = theta_y + gy.clone();
        let qx = a.clone() * ex.clone() - p.clone() * ey.clone();
        let qy = a * ey + p * ex;
        let ox = (qx - gx).reshape([b, z, 1, h, w]);
        let oy = (qy - gy).reshape([b, z, 1, h, w]);
        Tensor::cat(vec![ox, oy], 2).reshape([b, 2 * z, h, w])
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::*;
    use crate::geometry::{project, source_geometries};

    const H: usize = 6;
    const W: usize = 8;

    /// One source of a 64×48 pair (6×8 at 1/8) with pose T_src_from_ref
    /// = [R | t], R a rotation of `yaw` about the y axis.
    fn geometry(yaw: f64, t: [f64; 3], device: &Device) -> SourceGeometry {
        let k = [50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0];
        let intrinsics: Vec<f32> = k.iter().chain(k.iter()).map(|&v| v as f32).collect();
        let (c, s) = (yaw.cos(), yaw.sin());
        let pose = [c, 0.0, s, t[0], 0.0, 1.0, 0.0, t[1], -s, 0.0, c, t[2], 0.0, 0.0, 0.0, 1.0].map(|v| v as f32);
        let intrinsics = Tensor::<4>::from_data(TensorData::new(intrinsics, [1, 2, 3, 3]), device);
        let poses = Tensor::<4>::from_data(TensorData::new(pose.to_vec(), [1, 1, 4, 4]), device);
        source_geometries(&intrinsics, &poses, H, W).remove(0)
    }

    fn depth(f: impl Fn(usize, usize) -> f32, device: &Device) -> Tensor<4> {
        let d: Vec<f32> = (0..H * W).map(|i| f(i / W, i % W)).collect();
        Tensor::from_data(TensorData::new(d, [1, 1, H, W]), device)
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.try_to_vec_as::<f32>().unwrap()
    }

    /// Sample positions (x, y) of the window, `[z][pixel]`, from the
    /// projection `coords` `[1, h, w, 2]` and the lookup offsets.
    fn positions(coords: &[f32], offsets: &[f32], radius: usize) -> Vec<Vec<[f32; 2]>> {
        let k = 2 * radius + 1;
        (0..k * k)
            .map(|z| {
                let g = [(z % k) as f32 - radius as f32, (z / k) as f32 - radius as f32];
                (0..H * W).map(|p| [coords[2 * p] + g[0] + offsets[(2 * z) * H * W + p], coords[2 * p + 1] + g[1] + offsets[(2 * z + 1) * H * W + p]]).collect()
            })
            .collect()
    }

    /// For a general pose: the samples of the window's middle row lie on the
    /// epipolar line (within 1e-3 px of the 1/8 grid), in order of growing
    /// depth, spaced by the pixel shift of the relative depth change.
    #[test]
    fn the_along_samples_lie_on_the_epipolar_line_in_depth_order() {
        let device = Device::flex();
        let g = geometry(0.15, [0.4, -0.25, 0.1], &device);
        let d = depth(|r, c| 2.0 + 0.1 * c as f32 + 0.05 * r as f32, &device);
        let rho = 0.5;
        let frame = epipolar_frame(d.clone(), &g, Some(rho));
        let radius = 2;
        let coords = host(project(d.clone(), &g));
        let deeper = host(project(d.clone().mul_scalar(1.0 + 1e-3), &g));
        let far = host(project(d.clone().mul_scalar(3.0), &g));
        let spacing = host(frame.spacing.clone());
        let pos = positions(&coords, &host(frame.offsets(None, radius)), radius);
        let k = 2 * radius + 1;
        for p in 0..H * W {
            let at = [coords[2 * p], coords[2 * p + 1]];
            // The epipolar line through π(D) and π(3D).
            let line = [far[2 * p] - at[0], far[2 * p + 1] - at[1]];
            let n = (line[0] * line[0] + line[1] * line[1]).sqrt();
            let mut previous = f32::NEG_INFINITY;
            for ix in 0..k {
                let q = pos[radius * k + ix][p];
                let rel = [q[0] - at[0], q[1] - at[1]];
                let distance = (rel[0] * line[1] - rel[1] * line[0]).abs() / n;
                assert!(distance < 1e-3, "pixel {p}, sample {ix}: {distance} px off the epipolar line");
                let along = (rel[0] * line[0] + rel[1] * line[1]) / n;
                assert!(along > previous, "pixel {p}: samples not in order of depth");
                previous = along;
            }
            // The spacing is ρ·D·|dπ/dD| (a finite difference, within 1 %).
            let shift = ((deeper[2 * p] - at[0]).powi(2) + (deeper[2 * p + 1] - at[1]).powi(2)).sqrt() / 1e-3;
            let expected = (rho as f32 * shift).clamp(SPACING_RANGE.0, SPACING_RANGE.1);
            assert!((spacing[p] - expected).abs() <= 0.01 * expected, "pixel {p}: spacing {} against {expected}", spacing[p]);
        }
    }

    /// A rectified pair (the source translated along +x): the epipolar frame
    /// is the image frame, and with one-pixel steps the lookup offsets are
    /// the learned ones.
    #[test]
    fn a_rectified_pair_reads_in_image_axes() {
        let device = Device::flex();
        let g = geometry(0.0, [-0.3, 0.0, 0.0], &device);
        let d = depth(|r, c| 1.5 + 0.2 * (r + c) as f32, &device);
        let frame = epipolar_frame(d, &g, None);
        for (i, v) in host(frame.along.clone()).into_iter().enumerate() {
            let expected = if i < H * W { 1.0 } else { 0.0 };
            assert!((v - expected).abs() < 1e-6, "direction component {i}: {v}");
        }
        let radius = 1;
        let learned = Tensor::<4>::random([1, 2 * 9, H, W], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let offsets = frame.offsets(Some(learned.clone()), radius);
        let err = (offsets - learned).abs().max().into_scalar::<f32>();
        assert!(err < 1e-5, "offsets differ from the learned ones by {err}");
    }

    /// Zero baseline, a pixel at the epipole (forward motion: the epipole is
    /// the principal point, grid pixel (4, 3)) and points behind the source
    /// camera: image axes, one-pixel spacing, everything finite.
    #[test]
    fn degenerate_pixels_fall_back_to_image_axes() {
        let device = Device::flex();
        let cases = [
            ("zero baseline", geometry(0.1, [0.0, 0.0, 0.0], &device), depth(|_, _| 2.0, &device), None),
            ("the epipole", geometry(0.0, [0.0, 0.0, -0.5], &device), depth(|_, _| 2.0, &device), Some(3 * W + 4)),
            ("behind the source", geometry(0.0, [0.2, 0.0, -5.0], &device), depth(|_, _| 2.0, &device), None),
        ];
        for (what, g, d, only) in cases {
            let frame = epipolar_frame(d, &g, Some(0.1));
            let (along, spacing) = (host(frame.along.clone()), host(frame.spacing.clone()));
            assert!(along.iter().chain(&spacing).all(|v| v.is_finite()), "{what}: not finite");
            let pixels: Vec<usize> = only.map_or((0..H * W).collect(), |p| vec![p]);
            for p in pixels {
                assert_eq!((along[p], along[H * W + p], spacing[p]), (1.0, 0.0, 1.0), "{what}, pixel {p}");
            }
            let offsets = host(frame.offsets(None, 4));
            assert!(offsets.iter().all(|v| v.is_finite()), "{what}: offsets not finite");
        }
    }

    /// Spacing clamps: a tiny relative change gives the lower bound, a large
    /// one the upper bound.
    #[test]
    fn the_spacing_stays_in_its_pixel_range() {
        let device = Device::flex();
        let g = geometry(0.05, [0.3, 0.1, 0.0], &device);
        let d = depth(|_, _| 2.0, &device);
        let low = host(epipolar_frame(d.clone(), &g, Some(1e-6)).spacing);
        let high = host(epipolar_frame(d, &g, Some(1.0e3)).spacing);
        assert!(low.iter().all(|&s| s == SPACING_RANGE.0) && high.iter().all(|&s| s == SPACING_RANGE.1), "{low:?} {high:?}");
    }
}

#[cfg(test)]
mod model_tests {
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{Device, Tensor, TensorData};

    use super::Window;
    use crate::config::RamDepthConfig;
    use crate::model::{Upsampling, Views};

    /// The whole network with the epipolar window, trained one step on
    /// degenerate views: a source with no baseline, one moved straight
    /// forward (its epipole inside the image) and one behind the
    /// reference's points. Every gradient is finite.
    #[test]
    fn gradients_stay_finite_on_degenerate_views() {
        let device = Device::flex().autodiff();
        let config = RamDepthConfig::tiny().with_initial_step(Some(0.5)).with_window(Some(Window::Epipolar)).with_epipolar_step(Some(0.1));
        let model = config.init(&device);
        let mut views = Views::random(3, 32, 40, &device);
        let pose = |t: [f32; 3]| [1.0, 0.0, 0.0, t[0], 0.0, 1.0, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0];
        let poses: Vec<f32> = [pose([0.0, 0.0, 0.0]), pose([0.0, 0.0, -0.5]), pose([0.3, 0.0, -50.0])].concat();
        views.poses = Tensor::from_data(TensorData::new(poses, [1, 3, 4, 4]), &device);
        let prediction = model.forward(&views, 6, Upsampling::EveryIteration);
        let loss = prediction.depths.into_iter().map(|d| d.abs().mean()).reduce(|a, b| a + b).unwrap();
        let grads = loss.backward();
        struct Finite<'a>(&'a burn::tensor::Gradients, usize, Vec<String>);
        impl ModuleVisitor for Finite<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if let Some(g) = param.val().grad(self.0) {
                    self.1 += 1;
                    if !g.try_to_vec_as::<f32>().unwrap().iter().all(|v| v.is_finite()) {
                        self.2.push(format!("{:?}", param.id));
                    }
                }
            }
        }
        let mut check = Finite(&grads, 0, Vec::new());
        model.visit(&mut check);
        assert!(check.1 > 20, "gradients reached {} parameters", check.1);
        assert!(check.2.is_empty(), "non-finite gradients: {:?}", check.2);
    }
}
