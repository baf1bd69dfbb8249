//! Transforms on samples that keep images, intrinsics and depth consistent.
//!
//! Resizing follows the pixel-centre convention of [`crate::geometry`]: new
//! pixel c′ samples old coordinate c′/s, so K's first two rows scale by s
//! exactly. Images are box-filtered when shrinking and bilinear when
//! growing; depth is resampled nearest so no depth is invented across edges.

use rand::Rng;

use crate::augment::{flip_horizontal_in_place, ColorJitter};
use crate::error::{DataError, Result};
use crate::geometry::{crop_intrinsics, scale_intrinsics};
use crate::sample::{DepthMap, Image, MultiViewSample};

/// Per-output-pixel (source index, weight) lists along one axis.
fn axis_weights(old: usize, new: usize) -> Vec<Vec<(usize, f32)>> {
    let s = new as f64 / old as f64;
    let clamp = |p: i64| p.clamp(0, old as i64 - 1) as usize;
    (0..new)
        .map(|c| {
            let x = c as f64 / s;
            if s >= 1.0 {
                let x0 = x.floor();
                let f = (x - x0) as f32;
                vec![(clamp(x0 as i64), 1.0 - f), (clamp(x0 as i64 + 1), f)]
            } else {
                // Box of one output pixel's footprint, overlapped with each
                // source pixel [p − ½, p + ½]; outside pixels fold onto the edge.
                let half = 0.5 / s;
                let (lo, hi) = (x - half, x + half);
                let mut w = Vec::new();
                for p in (lo + 0.5).floor() as i64..=(hi + 0.5).floor() as i64 {
                    let overlap = (hi.min(p as f64 + 0.5) - lo.max(p as f64 - 0.5)).max(0.0);
                    if overlap > 0.0 {
                        w.push((clamp(p), (overlap / (hi - lo)) as f32));
                    }
                }
                w
            }
        })
        .collect()
}

/// Resizes an image to `width × height` (separable box / bilinear filter).
pub fn resize_image(img: &Image, width: usize, height: usize) -> Image {
    if (img.width, img.height) == (width, height) {
        return img.clone();
    }
    let (wx, wy) = (axis_weights(img.width, width), axis_weights(img.height, height));
    let mut out = Image::zeros(width, height);
    let mut rows = vec![0f32; img.height * width];
    for c in 0..3 {
        let plane = &img.data[c * img.width * img.height..(c + 1) * img.width * img.height];
        for y in 0..img.height {
            let src = &plane[y * img.width..(y + 1) * img.width];
            for (x, ws) in wx.iter().enumerate() {
                rows[y * width + x] = ws.iter().map(|&(i, w)| src[i] * w).sum();
            }
        }
        let dst = &mut out.data[c * width * height..(c + 1) * width * height];
        for (y, ws) in wy.iter().enumerate() {
            for x in 0..width {
                dst[y * width + x] = ws.iter().map(|&(i, w)| rows[i * width + x] * w).sum();
            }
        }
    }
    out
}

/// Nearest source index of each output pixel along an axis: round(c′/s).
fn nearest(old: usize, new: usize) -> Vec<usize> {
    let s = new as f64 / old as f64;
    (0..new).map(|c| ((c as f64 / s).round() as usize).min(old - 1)).collect()
}

/// Resizes a depth map by nearest sampling (validity travels with the value).
pub fn resize_depth(depth: &DepthMap, width: usize, height: usize) -> DepthMap {
    if (depth.width, depth.height) == (width, height) {
        return depth.clone();
    }
    let (nx, ny) = (nearest(depth.width, width), nearest(depth.height, height));
    let mut values = Vec::with_capacity(width * height);
    let mut valid = Vec::with_capacity(width * height);
    for &y in &ny {
        for &x in &nx {
            values.push(depth.values[y * depth.width + x]);
            valid.push(depth.valid[y * depth.width + x]);
        }
    }
    DepthMap { width, height, values, valid }
}

/// Resizes a depth map by nearest sampling of pixel centres: output pixel c
/// takes input pixel ⌊(c + ½)·old/new⌋, so that the image corners stay
/// where they are, as [`crate::geometry::scale_intrinsics`] scales K. What
/// `predict` brings a depth map back to a photo's size with (no value is
/// invented between a foreground and a background). [`resize_depth`] keeps
/// its own rounding, which the training data was made with.
pub fn resize_depth_nearest(depth: &DepthMap, width: usize, height: usize) -> DepthMap {
    let centres = |old: usize, new: usize| -> Vec<usize> { (0..new).map(|c| (((2 * c + 1) * old) / (2 * new)).min(old - 1)).collect() };
    let (nx, ny) = (centres(depth.width, width), centres(depth.height, height));
    let mut out = DepthMap::empty(width, height);
    for (y, &sy) in ny.iter().enumerate() {
        for (x, &sx) in nx.iter().enumerate() {
            out.values[y * width + x] = depth.values[sy * depth.width + sx];
            out.valid[y * width + x] = depth.valid[sy * depth.width + sx];
        }
    }
    out
}

/// Whether every view and the depth of `sample` are `width × height`.
fn at_size(sample: &MultiViewSample, (width, height): (usize, usize)) -> bool {
    let image = |i: &Image| (i.width, i.height) == (width, height);
    image(&sample.reference) && sample.sources.iter().all(image) && (sample.depth.width, sample.depth.height) == (width, height)
}

/// Resizes a whole sample, scaling every K.
pub fn resize(sample: &MultiViewSample, width: usize, height: usize) -> MultiViewSample {
    let (sx, sy) = (width as f64 / sample.width() as f64, height as f64 / sample.height() as f64);
    MultiViewSample {
        reference: resize_image(&sample.reference, width, height),
        sources: sample.sources.iter().map(|s| resize_image(s, width, height)).collect(),
        intrinsics: sample.intrinsics.iter().map(|k| scale_intrinsics(k, sx, sy)).collect(),
        extrinsics: sample.extrinsics.clone(),
        depth: resize_depth(&sample.depth, width, height),
        scale: sample.scale,
        id: sample.id.clone(),
    }
}

/// The `width × height` window of an image at (`x0`, `y0`); parts outside
/// the image repeat its edge (so this pads too).
pub fn window_image(img: &Image, x0: i64, y0: i64, width: usize, height: usize) -> Image {
    let mut out = Image::zeros(width, height);
    let cx = |x: usize| (x0 + x as i64).clamp(0, img.width as i64 - 1) as usize;
    let cy = |y: usize| (y0 + y as i64).clamp(0, img.height as i64 - 1) as usize;
    for c in 0..3 {
        for y in 0..height {
            for x in 0..width {
                *out.at_mut(c, x, y) = img.at(c, cx(x), cy(y));
            }
        }
    }
    out
}

/// The `width × height` window of a depth map at (`x0`, `y0`); parts outside
/// the map are invalid.
pub fn window_depth(depth: &DepthMap, x0: i64, y0: i64, width: usize, height: usize) -> DepthMap {
    let mut out = DepthMap::empty(width, height);
    for y in 0..height {
        for x in 0..width {
            let (sx, sy) = (x0 + x as i64, y0 + y as i64);
            if sx >= 0 && sy >= 0 && (sx as usize) < depth.width && (sy as usize) < depth.height {
                let i = sy as usize * depth.width + sx as usize;
                out.values[y * width + x] = depth.values[i];
                out.valid[y * width + x] = depth.valid[i];
            }
        }
    }
    out
}

/// A window of a whole sample, shifting every principal point.
pub fn window(sample: &MultiViewSample, x0: i64, y0: i64, width: usize, height: usize) -> MultiViewSample {
    MultiViewSample {
        reference: window_image(&sample.reference, x0, y0, width, height),
        sources: sample.sources.iter().map(|s| window_image(s, x0, y0, width, height)).collect(),
        intrinsics: sample.intrinsics.iter().map(|k| crop_intrinsics(k, x0 as f64, y0 as f64)).collect(),
        extrinsics: sample.extrinsics.clone(),
        depth: window_depth(&sample.depth, x0, y0, width, height),
        scale: sample.scale,
        id: sample.id.clone(),
    }
}

/// A random `width × height` crop (training augmentation).
pub fn random_crop(sample: &MultiViewSample, width: usize, height: usize, rng: &mut impl Rng) -> Result<MultiViewSample> {
    if width > sample.width() || height > sample.height() {
        return Err(DataError::Invalid(format!("{}: crop {width}×{height} larger than the sample's {}×{}", sample.id, sample.width(), sample.height())));
    }
    let x0 = rng.random_range(0..=sample.width() - width) as i64;
    let y0 = rng.random_range(0..=sample.height() - height) as i64;
    Ok(window(sample, x0, y0, width, height))
}

/// How to reach a size multiple of the network's stride.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fit {
    /// Edge-pad images at the bottom/right (padded depth is invalid); K unchanged.
    Pad,
    /// Crop at the bottom/right; K unchanged.
    Crop,
}

/// Pads or crops bottom/right to the next (or previous) multiple of `m`.
pub fn fit_to_multiple(sample: &MultiViewSample, m: usize, fit: Fit) -> Result<MultiViewSample> {
    let round = |v: usize| match fit {
        Fit::Pad => v.div_ceil(m) * m,
        Fit::Crop => v / m * m,
    };
    let (w, h) = (round(sample.width()), round(sample.height()));
    if w == 0 || h == 0 {
        return Err(DataError::Invalid(format!("{}: {}×{} has no crop to a multiple of {m}", sample.id, sample.width(), sample.height())));
    }
    Ok(window(sample, 0, 0, w, h))
}

/// Pose normalisation: s = mean over sources of ‖t‖ of T_src_from_ref; all
/// translations and the depth are divided by s (a change of world unit),
/// and `sample.scale` is multiplied by it. Returns s (1 when the sources
/// coincide with the reference and there is nothing to normalise).
pub fn normalise_poses(sample: &mut MultiViewSample) -> f64 {
    let poses = sample.poses();
    if poses.is_empty() {
        return 1.0;
    }
    let s = poses.iter().map(|p| (p[0][3].powi(2) + p[1][3].powi(2) + p[2][3].powi(2)).sqrt()).sum::<f64>() / poses.len() as f64;
    if !(s.is_finite() && s > 0.0) {
        return 1.0;
    }
    for e in &mut sample.extrinsics {
        for row in e.iter_mut().take(3) {
            row[3] /= s;
        }
    }
    for d in &mut sample.depth.values {
        *d = (f64::from(*d) / s) as f32;
    }
    sample.scale *= s;
    s
}

/// A chain of transforms applied in a fixed order: resize, random crop,
/// mirror, colour jitter, fit to a multiple, pose normalisation.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Pipeline {
    /// Resize to (width, height) first.
    pub resize: Option<(usize, usize)>,
    /// Then a random crop of (width, height).
    pub random_crop: Option<(usize, usize)>,
    /// Then mirror left–right with probability ½ (training augmentation).
    pub flip: bool,
    /// Then jitter the colours (training augmentation).
    pub color_jitter: Option<ColorJitter>,
    /// Then pad or crop to a multiple (8 for RAMDepth).
    pub fit_multiple: Option<(usize, Fit)>,
    /// Finally, normalise the poses' scale.
    pub normalise_poses: bool,
}

impl Pipeline {
    /// Applies the chain; `rng` drives the crop, the mirror and the jitter.
    pub fn apply(&self, mut sample: MultiViewSample, rng: &mut impl Rng) -> Result<MultiViewSample> {
        // A sample at the size already goes on as it is: a copy of every
        // view at its native size would cost as much as the decoding's
        // page faults, for the same values.
        if let Some((w, h)) = self.resize.filter(|&size| !at_size(&sample, size)) {
            sample = resize(&sample, w, h);
        }
        if let Some((w, h)) = self.random_crop {
            sample = random_crop(&sample, w, h, rng)?;
        }
        if self.flip && rng.random_bool(0.5) {
            flip_horizontal_in_place(&mut sample);
        }
        if let Some(jitter) = &self.color_jitter {
            jitter.apply(&mut sample, rng);
        }
        // A sample whose sides are multiples already needs no window.
        if let Some((m, fit)) = self.fit_multiple.filter(|&(m, _)| !(sample.width().is_multiple_of(m) && sample.height().is_multiple_of(m))) {
            sample = fit_to_multiple(&sample, m, fit)?;
        }
        if self.normalise_poses {
            normalise_poses(&mut sample);
        }
        Ok(sample)
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn nearest_by_pixel_centres_repeats_blocks_and_keeps_the_corners() {
        let small = DepthMap { width: 3, height: 2, values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], valid: vec![true, true, false, true, true, true] };
        let big = resize_depth_nearest(&small, 6, 4);
        let row = |y: usize| big.values[y * 6..(y + 1) * 6].to_vec();
        assert_eq!((row(0), row(1)), (vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0], vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0]));
        assert_eq!((row(2), row(3)), (vec![4.0, 4.0, 5.0, 5.0, 6.0, 6.0], vec![4.0, 4.0, 5.0, 5.0, 6.0, 6.0]));
        assert_eq!(&big.valid[..6], &[true, true, true, true, false, false], "validity travels with the value");
        // Down by 3 in x: the centre pixel of each block of three.
        let wide = DepthMap { width: 6, height: 1, values: (0..6).map(|v| v as f32).collect(), valid: vec![true; 6] };
        assert_eq!(resize_depth_nearest(&wide, 2, 1).values, vec![1.0, 4.0]);
        assert_eq!(resize_depth_nearest(&small, 3, 2), small, "the same size is a copy");
    }

    use super::*;
    use crate::geometry::{backproject, invert3, project, transform_point, IDENTITY4};
    use crate::sample::{DatasetKind, SampleId, ViewId};
    use rand::SeedableRng;

    fn ramp(w: usize, h: usize) -> Image {
        let mut img = Image::zeros(w, h);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    *img.at_mut(c, x, y) = (x as f32 * 0.5 + y as f32 * 0.25 + c as f32) / 100.0;
                }
            }
        }
        img
    }

    fn sample(w: usize, h: usize) -> MultiViewSample {
        let mut e1 = IDENTITY4;
        e1[0][3] = -0.5;
        e1[2][3] = 0.1;
        let k = [[w as f64, 0.0, w as f64 / 2.0], [0.0, w as f64, h as f64 / 2.0], [0.0, 0.0, 1.0]];
        let depth = DepthMap::from_raw(w, h, (0..w * h).map(|i| 2.0 + (i % w) as f32 * 0.01).collect());
        MultiViewSample {
            reference: ramp(w, h),
            sources: vec![ramp(w, h)],
            intrinsics: vec![k, k],
            extrinsics: vec![IDENTITY4, e1],
            depth,
            scale: 1.0,
            id: SampleId { dataset: DatasetKind::BlendedMvs, scene: "s".into(), reference: ViewId::new(0), sources: vec![ViewId::new(1)], light: None },
        }
    }

    #[test]
    fn box_weights_sum_to_one_and_centre_on_c_over_s() {
        for (old, new) in [(640, 160), (100, 30), (30, 100), (7, 7)] {
            let s = new as f64 / old as f64;
            for (c, ws) in axis_weights(old, new).iter().enumerate() {
                let total: f32 = ws.iter().map(|w| w.1).sum();
                assert!((total - 1.0).abs() < 1e-5, "{old}->{new} pixel {c}");
                let centre: f64 = ws.iter().map(|&(i, w)| i as f64 * f64::from(w)).sum();
                let want = c as f64 / s;
                // Clamping at the borders moves the centre. Inside it is exact
                // for integer factors; otherwise the partial end pixels bias
                // it by a few hundredths of a pixel (as any area filter).
                let tol = if old % new == 0 || new % old == 0 { 1e-4 } else { 0.05 };
                if want > 2.0 / s && want < old as f64 - 1.0 - 2.0 / s {
                    assert!((centre - want).abs() < tol, "{old}->{new} pixel {c}: {centre} vs {want}");
                }
            }
        }
    }

    #[test]
    fn resizing_a_linear_ramp_keeps_it_linear_with_scaled_coordinates() {
        // A ramp f(x, y) = a·x + b·y resized by s must read f(x′/s, y′/s)
        // away from the borders: that is what makes K scale by s exactly.
        let img = ramp(64, 48);
        let out = resize_image(&img, 16, 12);
        for y in 2..10 {
            for x in 2..14 {
                let want = (x as f32 * 4.0 * 0.5 + y as f32 * 4.0 * 0.25 + 1.0) / 100.0;
                assert!((out.at(1, x, y) - want).abs() < 1e-5);
            }
        }
        let up = resize_image(&ramp(16, 12), 32, 24);
        assert!((up.at(0, 5, 7) - (2.5 * 0.5 + 3.5 * 0.25) / 100.0).abs() < 1e-6);
    }

    #[test]
    fn resize_keeps_projection_consistent() {
        // A reference pixel and its depth map to the same source point before
        // and after resizing (at pixels that exist in both grids).
        let s = sample(64, 48);
        let r = resize(&s, 16, 12);
        assert_eq!(r.intrinsics[0][0][0], s.intrinsics[0][0][0] / 4.0);
        let (u, v) = (8usize, 4usize);
        let z = f64::from(r.depth.values[v * 16 + u]);
        assert_eq!(z, f64::from(s.depth.values[4 * v * 64 + 4 * u]));
        let pose = r.poses()[0];
        let p_small = project(&r.intrinsics[1], transform_point(&pose, backproject(&invert3(&r.intrinsics[0]).unwrap(), u as f64, v as f64, z))).unwrap();
        let p_big =
            project(&s.intrinsics[1], transform_point(&pose, backproject(&invert3(&s.intrinsics[0]).unwrap(), 4.0 * u as f64, 4.0 * v as f64, z))).unwrap();
        assert!((p_small.0 * 4.0 - p_big.0).abs() < 1e-9 && (p_small.1 * 4.0 - p_big.1).abs() < 1e-9);
    }

    #[test]
    fn crop_shifts_principal_point_and_content() {
        let s = sample(20, 10);
        let mut rng = crate::rng::SeededRng::seed_from_u64(3);
        let c = random_crop(&s, 8, 6, &mut rng).unwrap();
        let dx = s.intrinsics[0][0][2] - c.intrinsics[0][0][2];
        let dy = s.intrinsics[0][1][2] - c.intrinsics[0][1][2];
        let (x0, y0) = (dx as usize, dy as usize);
        assert_eq!(c.reference.at(2, 1, 2), s.reference.at(2, x0 + 1, y0 + 2));
        assert_eq!(c.depth.values[2 * 8 + 1], s.depth.values[(y0 + 2) * 20 + x0 + 1]);
        // Same seed, same crop.
        let again = random_crop(&s, 8, 6, &mut crate::rng::SeededRng::seed_from_u64(3)).unwrap();
        assert_eq!(again, c);
        assert!(random_crop(&s, 21, 6, &mut rng).is_err());
    }

    #[test]
    fn pad_and_crop_to_multiple_of_8() {
        let s = sample(20, 13);
        let p = fit_to_multiple(&s, 8, Fit::Pad).unwrap();
        assert_eq!((p.width(), p.height()), (24, 16));
        assert_eq!(p.intrinsics, s.intrinsics);
        assert_eq!(p.reference.at(0, 23, 15), s.reference.at(0, 19, 12), "edge padding");
        assert!(!p.depth.valid[15 * 24 + 23] && p.depth.values[15 * 24 + 23] == 0.0, "padded depth is invalid");
        assert!(p.depth.valid[12 * 24 + 19]);
        let c = fit_to_multiple(&s, 8, Fit::Crop).unwrap();
        assert_eq!((c.width(), c.height()), (16, 8));
        assert_eq!(c.reference.at(1, 3, 4), s.reference.at(1, 3, 4));
    }

    #[test]
    fn pose_normalisation_divides_translation_and_depth() {
        let mut s = sample(8, 4);
        let d0 = s.depth.values[3];
        let t = (0.5f64 * 0.5 + 0.1 * 0.1).sqrt();
        let got = normalise_poses(&mut s);
        assert!((got - t).abs() < 1e-12);
        let pose = s.poses()[0];
        let norm = (pose[0][3].powi(2) + pose[1][3].powi(2) + pose[2][3].powi(2)).sqrt();
        assert!((norm - 1.0).abs() < 1e-12);
        assert!((f64::from(s.depth.values[3]) - f64::from(d0) / t).abs() < 1e-6);
        assert!((s.scale - t).abs() < 1e-12);
    }

    #[test]
    fn pipeline_is_deterministic_for_a_seed() {
        let p = Pipeline {
            resize: Some((16, 8)),
            random_crop: Some((9, 7)),
            flip: true,
            color_jitter: Some(ColorJitter::new(0.3)),
            fit_multiple: Some((8, Fit::Pad)),
            normalise_poses: true,
        };
        let a = p.apply(sample(32, 16), &mut crate::rng::SeededRng::seed_from_u64(9)).unwrap();
        let b = p.apply(sample(32, 16), &mut crate::rng::SeededRng::seed_from_u64(9)).unwrap();
        assert_eq!(a, b);
        assert_eq!((a.width(), a.height()), (16, 8));
        assert!(a.check().is_ok());
    }
}
