//! All-pairs correlation volume and its bilinear lookup around the projected
//! pixel (SPEC, "Correlation volume" and iteration step 3).

use burn::tensor::{DType, Device, FloatDType, Int, Tensor, TensorData};
use rayon::prelude::*;

use crate::lookup_grad::{self, lookup_autodiff};
use crate::shifted_conv::{f32s, read_flex};

/// C[p, q] = ⟨F₀(p), Fᵢ(q)⟩ / √F for all pixel pairs of the 1/8 grid.
#[derive(Clone, Debug)]
pub struct CorrelationVolume {
    /// `[B·h·w, h·w]`: row p is the 2-D slice C[p, ·] flattened row-major.
    pub volume: Tensor<2>,
    pub batch: usize,
    pub height: usize,
    pub width: usize,
}

impl CorrelationVolume {
    /// `reference`, `source`: `[B, F, h, w]` features.
    pub fn new(reference: Tensor<4>, source: Tensor<4>) -> Self {
        let [b, f, h, w] = reference.dims();
        let f0 = reference.reshape([b, f, h * w]).swap_dims(1, 2);
        let fi = source.reshape([b, f, h * w]);
        let volume = f0.matmul(fi).div_scalar((f as f32).sqrt()).reshape([b * h * w, h * w]);
        Self { volume, batch: b, height: h, width: w }
    }

    /// Reads `Z = (2r+1)²` samples per reference pixel.
    ///
    /// `coords`: `[B, h, w, 2]` projected pixel (x, y) in the source;
    /// `offsets`: optional `[B, 2Z, h, w]` learned offsets (channel 2z = x,
    /// 2z+1 = y). Sample z = (2r+1)·iy + ix sits at
    /// (x + ix − r + Θ₂z, y + iy − r + Θ₂z₊₁). Returns `[B, Z, h, w]`.
    ///
    /// Bilinear with zeros outside the grid and pixel centres at integer
    /// coordinates, i.e. torch `grid_sample(align_corners=True,
    /// padding_mode="zeros")`. On flex one loop over the samples, with its
    /// own backward in training ([`crate::lookup_grad`]); elsewhere four
    /// gathers, whose backward is a scatter-add on every backend.
    ///
    /// The in-grid tests are made once per corner column and row, and the
    /// bilinear weights once per axis, rather than once per corner.
    pub fn lookup(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        if flex_inference(&[Some(&coords), offsets.as_ref()], &self.volume) {
            return self.lookup_flex(coords, offsets, radius);
        }
        if lookup_grad::applies(&self.volume, &coords, offsets.as_ref()) {
            return lookup_autodiff(self.volume.clone(), coords, offsets, [self.batch, self.height, self.width], radius);
        }
        self.lookup_gather(coords, offsets, radius)
    }

    pub(crate) fn lookup_gather(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let (b, h, w) = (self.batch, self.height, self.width);
        let side = 2 * radius + 1;
        let z = side * side;
        let device = coords.device();
        // Coordinates, weights and indices in f32 at any precision; only the
        // volume and the result are in the run's precision.
        let coords = coords.cast(FloatDType::F32);
        let (dx, dy) = window(radius, &device);
        // [B, h, w, 1] + [1, 1, 1, Z] → [B, h, w, Z]
        let mut x = coords.clone().slice_dim(3, 0..1) + dx.reshape([1, 1, 1, z]);
        let mut y = coords.slice_dim(3, 1..2) + dy.reshape([1, 1, 1, z]);
        if let Some(off) = offsets {
            let off = off.cast(FloatDType::F32).reshape([b, z, 2, h, w]).permute([0, 3, 4, 1, 2]); // [B, h, w, Z, 2]
            x = x + off.clone().slice_dim(4, 0..1).reshape([b, h, w, z]);
            y = y + off.slice_dim(4, 1..2).reshape([b, h, w, z]);
        }
        let x = x.reshape([b * h * w, z]);
        let y = y.reshape([b * h * w, z]);
        let x0 = x.clone().floor();
        let y0 = y.clone().floor();
        let fx = x - x0.clone();
        let fy = y - y0.clone();
        let x1 = x0.clone().add_scalar(1.0);
        let y1 = y0.clone().add_scalar(1.0);
        let within = |t: &Tensor<2>, last: usize| {
            t.clone().greater_equal_elem(0.0).bool_and(t.clone().lower_equal_elem(last as f32))
        };
        let (in_x0, in_x1, in_y0, in_y1) = (within(&x0, w - 1), within(&x1, w - 1), within(&y0, h - 1), within(&y1, h - 1));
        let col = |t: Tensor<2>| t.clamp(0.0, (w - 1) as f32);
        let row = |t: Tensor<2>| t.clamp(0.0, (h - 1) as f32).mul_scalar(w as f32);
        let (c0, c1, r0, r1) = (col(x0), col(x1), row(y0), row(y1));
        let (wx0, wy0) = (fx.clone().neg().add_scalar(1.0), fy.clone().neg().add_scalar(1.0));
        let mut out: Option<Tensor<2>> = None;
        for (c, r, wx, wy, in_x, in_y) in [
            (c0.clone(), r0.clone(), wx0.clone(), wy0.clone(), in_x0.clone(), in_y0.clone()),
            (c1.clone(), r0, fx.clone(), wy0, in_x1.clone(), in_y0),
            (c0, r1.clone(), wx0, fy.clone(), in_x0, in_y1.clone()),
            (c1, r1, fx, fy, in_x1, in_y1),
        ] {
            let index: Tensor<2, Int> = (r + c).int();
            let weight = (wx * wy).mask_fill(in_x.bool_and(in_y).bool_not(), 0.0);
            let v = self.volume.clone().gather(1, index).cast(FloatDType::F32) * weight;
            out = Some(match out {
                Some(o) => o + v,
                None => v,
            });
        }
        out.expect("four corners").cast(self.volume.dtype()).reshape([b, h, w, z]).permute([0, 3, 1, 2])
    }
}

impl CorrelationVolume {
    /// [`Self::lookup`] for f32 inference on flex, as one loop over the
    /// samples: the same arithmetic (corner weights, in-grid tests, the sum
    /// of the four corners in the same order) without the 20-odd
    /// intermediate tensors of the gather version, which has the backward.
    fn lookup_flex(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let device = coords.device();
        let (b, h, w) = (self.batch, self.height, self.width);
        let z = (2 * radius + 1) * (2 * radius + 1);
        let (coords, volume) = (read_flex(coords), read_flex(self.volume.clone()));
        let offsets = offsets.map(read_flex);
        let window = Window::new([b, h, w], radius, f32s(&coords), offsets.as_ref().map(f32s));
        let out = window.read(f32s(&volume));
        Tensor::from_data(TensorData::new(out, [b, z, h, w]), &device)
    }
}

/// The lookup's sample positions on one batch's `[B, h, w]` grid: what the
/// inference loop and the training op's forward and backward share.
pub(crate) struct Window<'a> {
    pub b: usize,
    pub h: usize,
    pub w: usize,
    pub radius: usize,
    /// `[B, h, w, 2]` (x, y).
    pub coords: &'a [f32],
    /// `[B, 2Z, h, w]`.
    pub offsets: Option<&'a [f32]>,
}

impl<'a> Window<'a> {
    pub fn new([b, h, w]: [usize; 3], radius: usize, coords: &'a [f32], offsets: Option<&'a [f32]>) -> Self {
        let window = Self { b, h, w, radius, coords, offsets };
        let (z, hw) = (window.samples(), h * w);
        assert_eq!(coords.len(), b * hw * 2, "coordinates of another grid");
        assert!(offsets.is_none_or(|o| o.len() == b * 2 * z * hw), "offsets of another grid or window");
        window
    }

    pub fn samples(&self) -> usize {
        (2 * self.radius + 1).pow(2)
    }

    /// Sample `zi` of pixel `p` of image `n`, as its bilinear corners.
    pub fn sample(&self, n: usize, zi: usize, p: usize) -> Bilinear {
        let (side, z, hw) = (2 * self.radius + 1, self.samples(), self.h * self.w);
        let r = self.radius as f32;
        let mut x = self.coords[(n * hw + p) * 2] + ((zi % side) as f32 - r);
        let mut y = self.coords[(n * hw + p) * 2 + 1] + ((zi / side) as f32 - r);
        if let Some(o) = self.offsets {
            x += o[(n * 2 * z + 2 * zi) * hw + p];
            y += o[(n * 2 * z + 2 * zi + 1) * hw + p];
        }
        Bilinear::new(x, y, self.w, self.h)
    }

    /// `[B, Z, h, w]` samples of `volume` (`[B·h·w, h·w]`): one task per
    /// image and sample index, each writing one output plane.
    pub fn read(&self, volume: &[f32]) -> Vec<f32> {
        let (z, hw) = (self.samples(), self.h * self.w);
        assert_eq!(volume.len(), self.b * hw * hw, "a volume of another grid");
        let mut out = vec![0f32; self.b * z * hw];
        out.par_chunks_exact_mut(hw).enumerate().for_each(|(k, plane)| {
            let (n, zi) = (k / z, k % z);
            for (p, value) in plane.iter_mut().enumerate() {
                *value = self.sample(n, zi, p).read(&volume[(n * hw + p) * hw..][..hw]);
            }
        });
        out
    }
}

/// `[B, h·w, K]` → `[B, K, h·w]`, one output plane per task.
pub(crate) fn transpose_samples(by_pixel: &[f32], b: usize, hw: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0f32; b * k * hw];
    out.par_chunks_exact_mut(hw).enumerate().for_each(|(plane, dst)| {
        let (n, ki) = (plane / k, plane % k);
        for (p, d) in dst.iter_mut().enumerate() {
            *d = by_pixel[(n * hw + p) * k + ki];
        }
    });
    out
}

/// A bilinear sample with zeros outside the grid: its four corners
/// (x0, y0), (x1, y0), (x0, y1), (x1, y1) as flat indices into an `h`×`w`
/// plane (`None` outside it) and its fractional position.
pub(crate) struct Bilinear {
    pub index: [Option<usize>; 4],
    pub fx: f32,
    pub fy: f32,
}

impl Bilinear {
    fn new(x: f32, y: f32, w: usize, h: usize) -> Self {
        let (x0, y0) = (x.floor(), y.floor());
        let (last_x, last_y) = ((w - 1) as f32, (h - 1) as f32);
        let at = |cx: f32, cy: f32| (cx >= 0.0 && cx <= last_x && cy >= 0.0 && cy <= last_y).then(|| cy as usize * w + cx as usize);
        let (x1, y1) = (x0 + 1.0, y0 + 1.0);
        Self { index: [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)], fx: x - x0, fy: y - y0 }
    }

    pub fn weights(&self) -> [f32; 4] {
        let (fx, fy) = (self.fx, self.fy);
        let (wx0, wy0) = (1.0 - fx, 1.0 - fy);
        [wx0 * wy0, fx * wy0, wx0 * fy, fx * fy]
    }

    /// Σ over the corners inside the grid of `f(corner, index)`, in order.
    /// Corners outside contribute nothing, whatever their weight (which is
    /// NaN for a NaN position): the gather version masks them the same way.
    fn sum(&self, f: impl Fn(usize, usize) -> f32) -> f32 {
        let mut s = 0.0;
        for (c, i) in self.index.iter().enumerate() {
            if let Some(i) = *i {
                s += f(c, i);
            }
        }
        s
    }

    /// The sampled value.
    pub fn read(&self, plane: &[f32]) -> f32 {
        let wt = self.weights();
        self.sum(|c, i| plane[i] * wt[c])
    }

    /// ∂value/∂x and ∂value/∂y: the weights' derivatives in fx and fy (the
    /// corners themselves do not move with the position).
    pub fn gradient(&self, plane: &[f32]) -> (f32, f32) {
        let (fx, fy) = (self.fx, self.fy);
        let d_fx = [fy - 1.0, 1.0 - fy, -fy, fy];
        let d_fy = [fx - 1.0, -fx, 1.0 - fx, fx];
        (self.sum(|c, i| plane[i] * d_fx[c]), self.sum(|c, i| plane[i] * d_fy[c]))
    }
}

/// Whether every tensor given is f32 on flex without autodiff.
fn flex_inference(tensors: &[Option<&Tensor<4>>], volume: &Tensor<2>) -> bool {
    let device = volume.device();
    !device.is_autodiff()
        && device == Device::flex()
        && volume.dtype() == DType::F32
        && tensors.iter().flatten().all(|t| t.dtype() == DType::F32 && t.device() == device)
}

/// The fixed (2r+1)² window: x and y displacement of sample z = side·iy + ix.
fn window(radius: usize, device: &Device) -> (Tensor<1>, Tensor<1>) {
    let side = 2 * radius + 1;
    let r = radius as f32;
    let dx: Vec<f32> = (0..side * side).map(|z| (z % side) as f32 - r).collect();
    let dy: Vec<f32> = (0..side * side).map(|z| (z / side) as f32 - r).collect();
    (
        Tensor::<1>::from_data(TensorData::new(dx, [side * side]), device).cast(FloatDType::F32),
        Tensor::<1>::from_data(TensorData::new(dy, [side * side]), device).cast(FloatDType::F32),
    )
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// The inference loop against the gather version on flex: samples inside,
    /// across and outside the grid edges, and projections behind the camera
    /// (−1e4), with and without offsets; every element within 1e-5.
    #[test]
    fn inference_lookup_matches_the_gather_version() {
        let device = Device::flex();
        let (b, f, h, w, radius) = (2, 8, 5, 7, 2);
        let volume = CorrelationVolume::new(
            Tensor::<4>::random([b, f, h, w], Distribution::Normal(0.0, 1.0), &device),
            Tensor::<4>::random([b, f, h, w], Distribution::Normal(0.0, 1.0), &device),
        );
        let xy = Tensor::<4>::random([b, h, w, 2], Distribution::Uniform(-3.0, 9.0), &device);
        // Every third pixel behind the camera.
        let behind: Vec<bool> = (0..b * h * w * 2).map(|i| (i / 2) % 3 == 0).collect();
        let mask = Tensor::<4, burn::tensor::Bool>::from_data(TensorData::new(behind, [b, h, w, 2]), &device);
        let coords = xy.mask_fill(mask, -1e4);
        let z = (2 * radius + 1) * (2 * radius + 1);
        let offsets = Tensor::<4>::random([b, 2 * z, h, w], Distribution::Normal(0.0, 1.5), &device);
        for offsets in [None, Some(offsets)] {
            let fast = volume.lookup(coords.clone(), offsets.clone(), radius);
            let gather = volume.lookup_gather(coords.clone(), offsets, radius);
            assert_eq!(fast.dims(), [b, z, h, w]);
            let err = (fast - gather).abs().max().into_scalar::<f32>();
            assert!(err < 1e-5, "lookups differ by {err}");
        }
    }
}
