//! The correlation lookup's arithmetic on f32 slices: the sample positions
//! of the (2r+1)² window around each projected pixel, their bilinear
//! corners, and the inference read. The training operation
//! ([`crate::lookup_grad`]) shares them, forward and backward.
//!
//! Bilinear with zeros outside the grid and pixel centres at integer
//! coordinates (torch `grid_sample(align_corners=True,
//! padding_mode="zeros")`), the same arithmetic as the model's gather
//! version: corner weights, in-grid tests, the four corners summed in the
//! same order.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::flex::{f32s, read_flex};

/// The lookup for f32 inference on flex, as one loop over the samples:
/// `volume` `[B·h·w, h·w]`, `coords` `[B, h, w, 2]`, `offsets` `[B, 2Z, h, w]`
/// → `[B, Z, h, w]`, without the 20-odd intermediate tensors of a
/// composition of burn's operations.
pub fn lookup(volume: Tensor<2>, coords: Tensor<4>, offsets: Option<Tensor<4>>, grid: [usize; 3], radius: usize) -> Tensor<4> {
    let device = coords.device();
    let [b, h, w] = grid;
    let z = (2 * radius + 1) * (2 * radius + 1);
    let (coords, volume) = (read_flex(coords), read_flex(volume));
    let offsets = offsets.map(read_flex);
    let out = Window::new(grid, radius, f32s(&coords), offsets.as_ref().map(f32s)).read(f32s(&volume));
    Tensor::from_data(TensorData::new(out, [b, z, h, w]), &device)
}

/// The lookup computed from the features instead of a volume, for f32
/// inference on flex: `reference` (already divided by √F) and `source`
/// `[B, h·w, F]` channels-last, `coords`, `offsets` as [`lookup`] →
/// `[B, Z, h, w]`. Each sample is Σ over its corners of wₖ·⟨F₀(p), Fᵢ(qₖ)⟩,
/// the value the volume's lookup reads at the same corners.
pub fn lookup_features(reference: Tensor<3>, source: Tensor<3>, coords: Tensor<4>, offsets: Option<Tensor<4>>, grid: [usize; 3], radius: usize) -> Tensor<4> {
    let device = coords.device();
    let [b, h, w] = grid;
    let f = reference.dims()[2];
    let z = (2 * radius + 1) * (2 * radius + 1);
    let (coords, reference, source) = (read_flex(coords), read_flex(reference), read_flex(source));
    let offsets = offsets.map(read_flex);
    let by_pixel = Window::new(grid, radius, f32s(&coords), offsets.as_ref().map(f32s)).read_features(f32s(&reference), f32s(&source), f);
    Tensor::from_data(TensorData::new(transpose_samples(&by_pixel, b, h * w, z), [b, z, h, w]), &device)
}

/// ⟨a, b⟩ in eight running sums, so that the compiler can keep them in one
/// SIMD register (a single running sum is a chain of dependent additions).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            lanes[l] += x[l] * y[l];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// The lookup's sample positions on one batch's `[B, h, w]` grid: what the
/// inference loop and the training op's forward and backward share.
pub struct Window<'a> {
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

    /// `[B, h·w, Z]` samples computed from `[B, h·w, F]` features (see
    /// [`lookup_features`]): one task per pixel.
    pub fn read_features(&self, reference: &[f32], source: &[f32], f: usize) -> Vec<f32> {
        let (z, hw) = (self.samples(), self.h * self.w);
        assert!(reference.len() == self.b * hw * f && source.len() == reference.len(), "features of another grid");
        let mut out = vec![0f32; self.b * hw * z];
        out.par_chunks_exact_mut(z).enumerate().for_each(|(k, samples)| {
            let (n, p) = (k / hw, k % hw);
            let r = &reference[k * f..][..f];
            for (zi, value) in samples.iter_mut().enumerate() {
                let s = self.sample(n, zi, p);
                let wt = s.weights();
                *value = s.sum(|c, i| dot(r, &source[(n * hw + i) * f..][..f]) * wt[c]);
            }
        });
        out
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
pub fn transpose_samples(by_pixel: &[f32], b: usize, hw: usize, k: usize) -> Vec<f32> {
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
pub struct Bilinear {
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
