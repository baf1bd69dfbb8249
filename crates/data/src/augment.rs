//! Training augmentation that keeps the cameras true: a horizontal mirror of
//! the whole scene, and photometric jitter of the images.

use rand::Rng;

use crate::geometry::{Mat3, Mat4};
use crate::sample::{Image, MultiViewSample};

/// Every view mirrored left–right, cameras and ground truth with it.
///
/// A mirrored image is the image of the mirrored world (x → −x) seen by the
/// mirrored camera, so the sample stays a consistent multi-view sample:
/// with F = diag(−1, 1, 1), each extrinsic becomes F·E·F (rotations stay
/// proper) and each K maps u → (W − 1) − u (pixel centres at integers):
/// cx → W − 1 − cx, skew → −skew. Depth along z is unchanged.
pub fn flip_horizontal(sample: &MultiViewSample) -> MultiViewSample {
    let mut out = sample.clone();
    flip_horizontal_in_place(&mut out);
    out
}

/// [`flip_horizontal`] without a copy of the sample.
pub fn flip_horizontal_in_place(sample: &mut MultiViewSample) {
    let w = sample.width() as f64;
    let width = sample.width();
    for img in std::iter::once(&mut sample.reference).chain(&mut sample.sources) {
        for row in img.data.chunks_mut(width) {
            row.reverse();
        }
    }
    for row in sample.depth.values.chunks_mut(width) {
        row.reverse();
    }
    for row in sample.depth.valid.chunks_mut(width) {
        row.reverse();
    }
    for k in &mut sample.intrinsics {
        *k = flip_intrinsics(k, w);
    }
    for e in &mut sample.extrinsics {
        *e = flip_extrinsic(e);
    }
}

fn flip_intrinsics(k: &Mat3, width: f64) -> Mat3 {
    let mut out = *k;
    out[0][1] = -k[0][1];
    out[0][2] = width - 1.0 - k[0][2];
    out
}

fn flip_extrinsic(e: &Mat4) -> Mat4 {
    // (F·E·F)[r][c] = f_r · E[r][c] · f_c with f = (−1, 1, 1, 1).
    let f = [-1.0, 1.0, 1.0, 1.0];
    std::array::from_fn(|r| std::array::from_fn(|c| f[r] * e[r][c] * f[c]))
}

/// Photometric jitter: per view, brightness, contrast and saturation
/// factors drawn from [1 − strength, 1 + strength] and a white balance (one
/// gain per channel) from [1 − strength/2, 1 + strength/2], results clamped
/// to [0, 1]. All views share one draw, except with probability
/// `asymmetric` where each view gets its own, so that matching learns to
/// survive exposure differences between views (RAFT's recipe: 0.2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorJitter {
    /// Spread of the factors around 1 (0 = none; 0.2–0.4 is typical).
    pub strength: f32,
    /// Probability that each view is jittered on its own.
    pub asymmetric: f64,
}

impl ColorJitter {
    /// Jitter of `strength` with RAFT's asymmetric probability of 0.2.
    pub fn new(strength: f32) -> Self {
        Self { strength, asymmetric: 0.2 }
    }

    /// Jitters every image of `sample` in place.
    pub fn apply(&self, sample: &mut MultiViewSample, rng: &mut impl Rng) {
        if self.strength <= 0.0 {
            return;
        }
        let shared = Jitter::draw(self.strength, rng);
        let each = rng.random_bool(self.asymmetric.clamp(0.0, 1.0));
        shared.apply(&mut sample.reference);
        for s in &mut sample.sources {
            let jitter = if each { Jitter::draw(self.strength, rng) } else { shared };
            jitter.apply(s);
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Jitter {
    brightness: f32,
    contrast: f32,
    saturation: f32,
    gains: [f32; 3],
}

impl Jitter {
    fn draw(s: f32, rng: &mut impl Rng) -> Self {
        let mut factor = |spread: f32| 1.0 + rng.random_range(-spread..=spread);
        Self { brightness: factor(s), contrast: factor(s), saturation: factor(s), gains: [factor(s / 2.0), factor(s / 2.0), factor(s / 2.0)] }
    }

    fn apply(&self, img: &mut Image) {
        let n = img.width * img.height;
        let (r, rest) = img.data.split_at_mut(n);
        let (g, b) = rest.split_at_mut(n);
        let gray = |p: [f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        // Brightness and white balance, then saturation around each
        // pixel's gray (which keeps the gray), then contrast around the
        // adjusted image's mean gray.
        let mut total = 0.0f64;
        for i in 0..n {
            let mut px = [r[i], g[i], b[i]];
            for (c, v) in px.iter_mut().enumerate() {
                *v *= self.brightness * self.gains[c];
            }
            let y = gray(px);
            total += f64::from(y);
            (r[i], g[i], b[i]) = (y + (px[0] - y) * self.saturation, y + (px[1] - y) * self.saturation, y + (px[2] - y) * self.saturation);
        }
        let mean = (total / n.max(1) as f64) as f32;
        for v in img.data.iter_mut() {
            *v = (mean + (*v - mean) * self.contrast).clamp(0.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{backproject, invert3, project, relative_pose, transform_point, IDENTITY4};
    use crate::sample::{DatasetKind, DepthMap, SampleId, ViewId};
    use rand::SeedableRng;

    /// A reference and one source rotated about y and translated, looking
    /// at a slanted plane: enough to make a wrong sign in F·E·F or cx show.
    fn sample() -> MultiViewSample {
        let (w, h) = (20, 12);
        let k = [[30.0, 0.5, 8.3], [0.0, 28.0, 5.1], [0.0, 0.0, 1.0]];
        let (c, s) = (0.2f64.cos(), 0.2f64.sin());
        let mut e1 = IDENTITY4;
        e1[0] = [c, 0.0, s, -0.4];
        e1[2] = [-s, 0.0, c, 0.1];
        e1[1][3] = 0.05;
        let mut e0 = IDENTITY4;
        e0[0][3] = 0.3;
        let img = |offset: f32| {
            let mut im = Image::zeros(w, h);
            for (i, v) in im.data.iter_mut().enumerate() {
                *v = ((i as f32 * 0.37 + offset).sin() + 1.0) / 2.0;
            }
            im
        };
        let depth = DepthMap::from_raw(w, h, (0..w * h).map(|i| 2.0 + (i % w) as f32 * 0.05 + (i / w) as f32 * 0.02).collect());
        MultiViewSample {
            reference: img(0.0),
            sources: vec![img(1.0)],
            intrinsics: vec![k, k],
            extrinsics: vec![e0, e1],
            depth,
            scale: 1.0,
            id: SampleId { dataset: DatasetKind::BlendedMvs, scene: "s".into(), reference: ViewId::new(0), sources: vec![ViewId::new(1)], light: None },
        }
    }

    /// Where reference pixel (u, v) at depth z lands in source 1.
    fn reproject(s: &MultiViewSample, u: f64, v: f64, z: f64) -> [f64; 2] {
        let x = backproject(&invert3(&s.intrinsics[0]).unwrap(), u, v, z);
        let y = transform_point(&relative_pose(&s.extrinsics[0], &s.extrinsics[1]), x);
        project(&s.intrinsics[1], y).unwrap().into()
    }

    #[test]
    fn a_flipped_sample_reprojects_to_the_mirrored_pixels() {
        let s = sample();
        let f = flip_horizontal(&s);
        let w = s.width() as f64;
        for (u, v) in [(0.0, 0.0), (3.0, 7.0), (19.0, 11.0), (11.5, 4.25)] {
            let z = 2.7;
            let [us, vs] = reproject(&s, u, v, z);
            let [uf, vf] = reproject(&f, w - 1.0 - u, v, z);
            assert!((uf - (w - 1.0 - us)).abs() < 1e-9 && (vf - vs).abs() < 1e-9, "({u}, {v}): ({us}, {vs}) vs ({uf}, {vf})");
        }
        // Images and depth are mirrored, rotations stay proper rotations.
        assert_eq!(f.reference.at(1, 0, 3), s.reference.at(1, 19, 3));
        assert_eq!(f.sources[0].at(2, 5, 9), s.sources[0].at(2, 14, 9));
        assert_eq!(f.depth.values[2 * 20], s.depth.values[2 * 20 + 19]);
        let r = f.extrinsics[1];
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        assert!((det - 1.0).abs() < 1e-12);
        // Twice is the identity.
        assert_eq!(flip_horizontal(&f), s);
        assert!(f.check().is_ok());
    }

    #[test]
    fn jitter_factors_act_as_named() {
        let img = sample().reference;
        let with = |brightness, contrast, saturation, gains| {
            let mut out = img.clone();
            Jitter { brightness, contrast, saturation, gains }.apply(&mut out);
            out
        };
        // Brightness scales every value (clamped to 1).
        let bright = with(1.2, 1.0, 1.0, [1.0; 3]);
        assert!(bright.data.iter().zip(&img.data).all(|(b, v)| (b - (v * 1.2).min(1.0)).abs() < 1e-6));
        // Saturation 0 leaves each pixel's gray in all three channels.
        let gray = with(1.0, 1.0, 0.0, [1.0; 3]);
        let (x, y) = (7, 4);
        let expected = 0.299 * img.at(0, x, y) + 0.587 * img.at(1, x, y) + 0.114 * img.at(2, x, y);
        assert!((0..3).all(|c| (gray.at(c, x, y) - expected).abs() < 1e-6));
        // Contrast 0 turns the image into its mean gray.
        let flat = with(1.0, 0.0, 1.0, [1.0; 3]);
        let n = (img.width * img.height) as f32;
        let mean: f32 = (0..img.height)
            .flat_map(|y| (0..img.width).map(move |x| (x, y)))
            .map(|(x, y)| 0.299 * img.at(0, x, y) + 0.587 * img.at(1, x, y) + 0.114 * img.at(2, x, y))
            .sum::<f32>()
            / n;
        assert!(flat.data.iter().all(|v| (v - mean).abs() < 1e-5));
        // A white-balance gain touches its own channel only.
        let red = with(1.0, 1.0, 1.0, [0.5, 1.0, 1.0]);
        assert!((red.at(0, x, y) - 0.5 * img.at(0, x, y)).abs() < 1e-6 && (red.at(1, x, y) - img.at(1, x, y)).abs() < 1e-6);
    }

    #[test]
    fn color_jitter_changes_images_within_range_and_leaves_geometry() {
        let s = sample();
        let mut rng = crate::rng::SeededRng::seed_from_u64(3);
        let mut j = s.clone();
        ColorJitter::new(0.4).apply(&mut j, &mut rng);
        assert_ne!(j.reference, s.reference);
        assert!(j.reference.data.iter().chain(&j.sources[0].data).all(|v| (0.0..=1.0).contains(v)));
        assert_eq!((j.intrinsics.clone(), j.extrinsics.clone(), j.depth.clone()), (s.intrinsics.clone(), s.extrinsics.clone(), s.depth.clone()));
        // Symmetric jitter (asymmetric = 0) treats identical views identically.
        let mut twins = s.clone();
        twins.sources[0] = twins.reference.clone();
        ColorJitter { strength: 0.4, asymmetric: 0.0 }.apply(&mut twins, &mut rng);
        assert_eq!(twins.sources[0], twins.reference);
        // Fully asymmetric jitter does not.
        let mut twins = s.clone();
        twins.sources[0] = twins.reference.clone();
        ColorJitter { strength: 0.4, asymmetric: 1.0 }.apply(&mut twins, &mut rng);
        assert_ne!(twins.sources[0], twins.reference);
        // Strength 0 is the identity.
        let mut same = s.clone();
        ColorJitter::new(0.0).apply(&mut same, &mut rng);
        assert_eq!(same, s);
    }
}
