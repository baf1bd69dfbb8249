//! The simplest task that only matching solves: a randomly textured
//! fronto-parallel plane at a random depth, seen by a rectified stereo pair
//! with a unit baseline (what pose normalisation makes of any baseline).
//!
//! The texture is defined in reference pixels, so its look says nothing
//! about the depth: from the reference alone the best guess is a constant,
//! and only the disparity f·b/Z in the source tells Z. A network that trains
//! on it and beats that constant (and loses the gain with another plane's
//! source image) has learnt to match. Batches depend only on (seed, step).

use burn::tensor::{Device, Tensor, TensorData};
use ramdepth_model::Views;

use ramdepth_train::trainer::{Batch, BatchSource, ValSample};
use ramdepth_train::TrainError;

/// Generator of plane-stereo samples.
#[derive(Clone, Debug)]
pub struct PlaneStereo {
    pub height: usize,
    pub width: usize,
    /// Depth range of the plane (baseline 1), drawn log-uniformly.
    pub depth: (f64, f64),
    /// Focal length in pixels as a fraction of the width.
    pub focal: f64,
    pub seed: u64,
}

impl PlaneStereo {
    /// Disparities of 1–4 cells of the 1/8 grid at f = w/2: depths 2–8.
    pub fn new(height: usize, width: usize, seed: u64) -> Self {
        Self { height, width, depth: (2.0, 8.0), focal: 0.5, seed }
    }

    /// The depth and texture of plane `index`.
    fn plane(&self, index: u64) -> (f64, Texture) {
        let mut rng = SplitMix(self.seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let (lo, hi) = (self.depth.0.ln(), self.depth.1.ln());
        let z = (lo + rng.unit() * (hi - lo)).exp();
        (z, Texture::new(&mut rng))
    }

    fn disparity(&self, z: f64) -> f64 {
        self.focal * self.width as f64 / z
    }

    /// Sample `index`: its views and the plane's depth.
    pub fn sample(&self, index: u64, device: &Device) -> (Views, f32) {
        let (z, texture) = self.plane(index);
        (self.views(&texture, &texture, self.disparity(z), device), z as f32)
    }

    /// Sample `index` with the source image of sample `donor` (another
    /// plane and texture), the camera kept.
    pub fn foreign(&self, index: u64, donor: u64, device: &Device) -> Views {
        let (_, texture) = self.plane(index);
        let (z_other, other_texture) = self.plane(donor);
        self.views(&texture, &other_texture, self.disparity(z_other), device)
    }

    fn views(&self, reference: &Texture, source: &Texture, disparity: f64, device: &Device) -> Views {
        let (h, w) = (self.height, self.width);
        let image = |t: &Texture, shift: f64| -> Vec<f32> {
            (0..3).flat_map(|c| (0..h).flat_map(move |y| (0..w).map(move |x| t.at(x as f64 + shift, y as f64, c)))).collect()
        };
        let f = (self.focal * w as f64) as f32;
        let k = [f, 0.0, w as f32 / 2.0, 0.0, f, h as f32 / 2.0, 0.0, 0.0, 1.0];
        // Right camera: T_src_from_ref has t = (−1, 0, 0); a point at pixel u
        // of the reference lands at u − f/Z, so the source at x shows the
        // reference texture at x + disparity.
        let pose = [1.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0f32];
        Views {
            reference: Tensor::from_data(TensorData::new(image(reference, 0.0), [1, 3, h, w]), device),
            sources: Tensor::from_data(TensorData::new(image(source, disparity), [1, 1, 3, h, w]), device),
            intrinsics: Tensor::from_data(TensorData::new(k.repeat(2), [1, 2, 3, 3]), device),
            poses: Tensor::from_data(TensorData::new(pose.to_vec(), [1, 1, 4, 4]), device),
            cameras: None,
        }
    }

    /// `count` validation samples (indices from 2⁴⁰ on, never trained on),
    /// each also with the next one's source image.
    pub fn validation(&self, count: usize, device: &Device) -> Vec<ValSample> {
        let base = 1u64 << 40;
        (0..count as u64)
            .map(|i| {
                let (views, z) = self.sample(base + i, device);
                let foreign = Some(self.foreign(base + i, base + (i + 1) % count as u64, device));
                ValSample { views, foreign, gt: vec![z; self.height * self.width], scale: 1.0, scene: format!("plane{i}") }
            })
            .collect()
    }
}

impl BatchSource for PlaneStereo {
    fn batch(&mut self, step: usize, device: &Device) -> Result<Batch, TrainError> {
        let (views, z) = self.sample(step as u64, device);
        let gt = Tensor::<4>::full([1, 1, self.height, self.width], z, device);
        Ok(Batch { views, gt })
    }

    fn len(&self) -> usize {
        usize::MAX
    }
}

/// Two octaves of bilinear value noise per channel, with random phases:
/// continuous, so a sub-pixel shift is exact, and with detail at the 1/8
/// grid's scale.
struct Texture {
    grids: Vec<(f64, Vec<f32>)>,
}

const GRID: usize = 64;

impl Texture {
    fn new(rng: &mut SplitMix) -> Self {
        let grids = [5.0, 13.0].iter().map(|&cell| (cell, (0..3 * GRID * GRID).map(|_| (rng.unit() * 2.0 - 1.0) as f32).collect())).collect();
        Self { grids }
    }

    fn at(&self, x: f64, y: f64, c: usize) -> f32 {
        self.grids
            .iter()
            .map(|(cell, g)| {
                let (gx, gy) = (x / cell + 7.0, y / cell + 7.0);
                let (x0, y0) = (gx.floor(), gy.floor());
                let (fx, fy) = ((gx - x0) as f32, (gy - y0) as f32);
                let at = |i: f64, j: f64| g[(c * GRID + (j as usize) % GRID) * GRID + (i as usize) % GRID];
                (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1.0, y0)) + fy * ((1.0 - fx) * at(x0, y0 + 1.0) + fx * at(x0 + 1.0, y0 + 1.0))
            })
            .sum()
    }
}

/// A tiny deterministic generator (SplitMix64), so that samples depend on
/// nothing but (seed, index).
struct SplitMix(u64);

impl SplitMix {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}
