//! RAMDepth's evaluation metrics: per image over valid pixels (gt > 0 and
//! finite), MAE, RMSE and the fraction of pixels with |pred − gt| > τ for
//! τ ∈ {1, 2, 3, 4, 8}; then the mean over images (not pooled over pixels).
//!
//! [`RelativeDepthMetrics`] are the metrics the multi-view depth benchmarks
//! report (the Robust Multi-View Depth Benchmark, Schröppel et al. 2022):
//! absolute and squared relative error, RMSE, δ < 1.25 and the inlier ratio
//! at 1.03, each without scaling and with per-image median scaling.

use serde::Serialize;

pub const THRESHOLDS: [f64; 5] = [1.0, 2.0, 3.0, 4.0, 8.0];

/// Metrics of one image, or their mean over images.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DepthMetrics {
    pub mae: f64,
    pub rmse: f64,
    /// MAE divided by the image's mean valid ground truth: comparable across
    /// scenes of different scale (not one of the paper's metrics).
    pub rel_mae: f64,
    /// Fractions (0–1) above each of [`THRESHOLDS`].
    pub above: [f64; 5],
    /// Valid pixels (summed over images for a mean).
    pub pixels: usize,
    /// Images that contributed.
    pub images: usize,
}

/// Metrics of one image; `None` when it has no valid pixel, so that an
/// empty mask never becomes a number.
pub fn image_metrics(pred: &[f32], gt: &[f32]) -> Option<DepthMetrics> {
    assert_eq!(pred.len(), gt.len(), "prediction and ground truth differ in size");
    let (mut n, mut abs, mut sq, mut above, mut gt_sum) = (0usize, 0f64, 0f64, [0usize; 5], 0f64);
    for (&p, &g) in pred.iter().zip(gt) {
        if !(g.is_finite() && g > 0.0) {
            continue;
        }
        let e = (p as f64 - g as f64).abs();
        let e = if e.is_nan() { f64::INFINITY } else { e };
        n += 1;
        gt_sum += g as f64;
        abs += e;
        sq += e * e;
        for (count, t) in above.iter_mut().zip(THRESHOLDS) {
            *count += (e > t) as usize;
        }
    }
    (n > 0).then(|| DepthMetrics {
        mae: abs / n as f64,
        rmse: (sq / n as f64).sqrt(),
        rel_mae: abs / gt_sum,
        above: above.map(|c| c as f64 / n as f64),
        pixels: n,
        images: 1,
    })
}

/// A reference no depth network should need to beat by luck: each image
/// predicted as one constant, its own true median depth (which no real
/// method knows). A model that scores near it has learnt the scale and little
/// of the structure; multi-view matching is what gets below it.
pub fn oracle_constant_metrics(gt: &[f32]) -> Option<DepthMetrics> {
    let mut valid: Vec<f32> = gt.iter().copied().filter(|g| g.is_finite() && *g > 0.0).collect();
    if valid.is_empty() {
        return None;
    }
    let mid = valid.len() / 2;
    let median = *valid.select_nth_unstable_by(mid, f32::total_cmp).1;
    image_metrics(&vec![median; gt.len()], gt)
}

/// The relative-error metrics of one prediction (see [`RelativeDepthMetrics`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RelativeErrors {
    /// Mean |d − g| / g.
    pub abs_rel: f64,
    /// Mean (d − g)² / g.
    pub sq_rel: f64,
    /// sqrt(mean (d − g)²).
    pub rmse: f64,
    /// Fraction (0–1) of pixels with max(d/g, g/d) < 1.25.
    pub delta_1_25: f64,
    /// Fraction (0–1) of pixels with max(d/g, g/d) < 1.03 (the Robust MVD
    /// Benchmark's inlier ratio).
    pub inlier_1_03: f64,
}

impl RelativeErrors {
    fn of(pred: &[f32], gt: &[f32], scale: f64) -> Self {
        let (mut n, mut sum) = (0usize, Self::default());
        for (&p, &g) in pred.iter().zip(gt) {
            if !valid_gt(g) {
                continue;
            }
            let (d, g) = (p as f64 * scale, g as f64);
            let e = if d.is_finite() { d - g } else { f64::INFINITY };
            // A prediction ≤ 0 or not finite is no inlier at any threshold.
            let ratio = if d.is_finite() && d > 0.0 { (d / g).max(g / d) } else { f64::INFINITY };
            n += 1;
            sum.abs_rel += e.abs() / g;
            sum.sq_rel += e * e / g;
            sum.rmse += e * e;
            sum.delta_1_25 += (ratio < 1.25) as usize as f64;
            sum.inlier_1_03 += (ratio < 1.03) as usize as f64;
        }
        let k = n.max(1) as f64;
        Self { abs_rel: sum.abs_rel / k, sq_rel: sum.sq_rel / k, rmse: (sum.rmse / k).sqrt(), delta_1_25: sum.delta_1_25 / k, inlier_1_03: sum.inlier_1_03 / k }
    }

    fn add(&mut self, o: &Self) {
        self.abs_rel += o.abs_rel;
        self.sq_rel += o.sq_rel;
        self.rmse += o.rmse;
        self.delta_1_25 += o.delta_1_25;
        self.inlier_1_03 += o.inlier_1_03;
    }

    fn divided(&self, k: f64) -> Self {
        Self { abs_rel: self.abs_rel / k, sq_rel: self.sq_rel / k, rmse: self.rmse / k, delta_1_25: self.delta_1_25 / k, inlier_1_03: self.inlier_1_03 / k }
    }
}

/// The multi-view depth benchmarks' metrics of one image, or their mean
/// over images: over pixels with valid ground truth g (> 0 and finite), the
/// prediction d as it is (`raw`) and multiplied by median(g) / median(d)
/// (`median_scaled`; the medians over the valid pixels, d's over those where
/// it is also positive and finite; without such a pixel the scale is 1).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RelativeDepthMetrics {
    pub raw: RelativeErrors,
    pub median_scaled: RelativeErrors,
    /// The median-scaling factor median(g) / median(d) (its mean over images
    /// for a mean).
    pub scale: f64,
    /// Valid pixels (summed over images for a mean).
    pub pixels: usize,
    /// Images that contributed.
    pub images: usize,
}

fn valid_gt(g: f32) -> bool {
    g.is_finite() && g > 0.0
}

fn median(values: &mut [f32]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    Some(*values.select_nth_unstable_by(mid, f32::total_cmp).1 as f64)
}

/// [`RelativeDepthMetrics`] of one image; `None` without a valid pixel.
pub fn relative_metrics(pred: &[f32], gt: &[f32]) -> Option<RelativeDepthMetrics> {
    assert_eq!(pred.len(), gt.len(), "prediction and ground truth differ in size");
    let mut g_valid: Vec<f32> = gt.iter().copied().filter(|&g| valid_gt(g)).collect();
    let pixels = g_valid.len();
    let g_median = median(&mut g_valid)?;
    let mut d_valid: Vec<f32> = pred.iter().zip(gt).filter(|&(&d, &g)| valid_gt(g) && d.is_finite() && d > 0.0).map(|(&d, _)| d).collect();
    let scale = median(&mut d_valid).map_or(1.0, |d| g_median / d);
    Some(RelativeDepthMetrics { raw: RelativeErrors::of(pred, gt, 1.0), median_scaled: RelativeErrors::of(pred, gt, scale), scale, pixels, images: 1 })
}

/// [`relative_metrics`] of each image predicted as its own true median
/// (see [`oracle_constant_metrics`]).
pub fn oracle_constant_relative_metrics(gt: &[f32]) -> Option<RelativeDepthMetrics> {
    let mut valid: Vec<f32> = gt.iter().copied().filter(|&g| valid_gt(g)).collect();
    let m = median(&mut valid)? as f32;
    relative_metrics(&vec![m; gt.len()], gt)
}

/// Running mean of [`RelativeDepthMetrics`] over images.
#[derive(Clone, Debug, Default)]
pub struct RelativeMean {
    sum: RelativeDepthMetrics,
}

impl RelativeMean {
    pub fn add(&mut self, m: &RelativeDepthMetrics) {
        self.sum.raw.add(&m.raw);
        self.sum.median_scaled.add(&m.median_scaled);
        self.sum.scale += m.scale;
        self.sum.pixels += m.pixels;
        self.sum.images += m.images;
    }

    /// The mean of `metrics`, or `None` over zero images.
    pub fn over<'a>(metrics: impl IntoIterator<Item = &'a RelativeDepthMetrics>) -> Option<RelativeDepthMetrics> {
        let mut mean = Self::default();
        metrics.into_iter().for_each(|m| mean.add(m));
        mean.mean()
    }

    /// The mean, or `None` over zero images.
    pub fn mean(&self) -> Option<RelativeDepthMetrics> {
        let k = self.sum.images as f64;
        (self.sum.images > 0).then(|| RelativeDepthMetrics {
            raw: self.sum.raw.divided(k),
            median_scaled: self.sum.median_scaled.divided(k),
            scale: self.sum.scale / k,
            pixels: self.sum.pixels,
            images: self.sum.images,
        })
    }
}

/// A table of [`RelativeDepthMetrics`]: one row per (label, metrics), the
/// unscaled columns then the median-scaled ones.
pub fn relative_table(rows: &[(String, Option<RelativeDepthMetrics>)]) -> String {
    let mut out = String::from(
        "| | images | abs rel | sq rel | RMSE | δ<1.25 | inl.<1.03 | abs rel (med.) | sq rel (med.) | RMSE (med.) | δ<1.25 (med.) | inl.<1.03 (med.) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (label, m) in rows {
        match m {
            Some(m) => {
                out += &format!("| {label} | {} |", m.images);
                for e in [&m.raw, &m.median_scaled] {
                    out += &format!(" {:.4} | {:.4} | {:.4} | {:.3} | {:.3} |", e.abs_rel, e.sq_rel, e.rmse, e.delta_1_25, e.inlier_1_03);
                }
                out += "\n";
            }
            None => out += &format!("| {label} | 0 | no valid pixel | | | | | | | | | |\n"),
        }
    }
    out
}

/// Running mean over images.
#[derive(Clone, Debug, Default)]
pub struct MetricsMean {
    sum: DepthMetrics,
}

impl MetricsMean {
    pub fn add(&mut self, m: &DepthMetrics) {
        self.sum.mae += m.mae;
        self.sum.rmse += m.rmse;
        self.sum.rel_mae += m.rel_mae;
        for (s, a) in self.sum.above.iter_mut().zip(m.above) {
            *s += a;
        }
        self.sum.pixels += m.pixels;
        self.sum.images += m.images;
    }

    /// The mean of `metrics`, or `None` over zero images.
    pub fn over<'a>(metrics: impl IntoIterator<Item = &'a DepthMetrics>) -> Option<DepthMetrics> {
        let mut mean = Self::default();
        metrics.into_iter().for_each(|m| mean.add(m));
        mean.mean()
    }

    /// The mean, or `None` over zero images.
    pub fn mean(&self) -> Option<DepthMetrics> {
        let k = self.sum.images as f64;
        (self.sum.images > 0).then(|| DepthMetrics {
            mae: self.sum.mae / k,
            rmse: self.sum.rmse / k,
            rel_mae: self.sum.rel_mae / k,
            above: self.sum.above.map(|a| a / k),
            pixels: self.sum.pixels,
            images: self.sum.images,
        })
    }
}

/// A metrics table: one row per (label, metrics).
pub fn table(rows: &[(String, Option<DepthMetrics>)]) -> String {
    let mut out = String::from("| | images | MAE | RMSE | rel. MAE | >1 | >2 | >3 | >4 | >8 |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for (label, m) in rows {
        match m {
            Some(m) => {
                out += &format!("| {label} | {} | {:.4} | {:.4} | {:.4} |", m.images, m.mae, m.rmse, m.rel_mae);
                for a in m.above {
                    out += &format!(" {:.3} |", a);
                }
                out += "\n";
            }
            None => out += &format!("| {label} | 0 | no valid pixel | | | | | | | |\n"),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_by_hand() {
        // errors 0.5, 1.5, 2.5, 9 on valid pixels; gt 0 and NaN excluded
        let gt = [2.0, 2.0, 2.0, 10.0, 0.0, f32::NAN];
        let pred = [2.5, 0.5, 4.5, 1.0, 7.0, 3.0];
        let m = image_metrics(&pred, &gt).unwrap();
        assert_eq!(m.pixels, 4);
        assert!((m.mae - 13.5 / 4.0).abs() < 1e-12);
        assert!((m.rmse - ((0.25 + 2.25 + 6.25 + 81.0) / 4.0f64).sqrt()).abs() < 1e-12);
        assert_eq!(m.above, [0.75, 0.5, 0.25, 0.25, 0.25]);
        assert!((m.rel_mae - 13.5 / 16.0).abs() < 1e-12);
    }

    #[test]
    fn no_valid_pixel_is_no_number() {
        assert!(image_metrics(&[1.0, 2.0], &[0.0, f32::INFINITY]).is_none());
        assert!(MetricsMean::default().mean().is_none());
    }

    #[test]
    fn mean_is_per_image_not_pooled() {
        let a = image_metrics(&[1.0], &[2.0]).unwrap(); // MAE 1 over 1 pixel
        let b = image_metrics(&[3.0, 3.0, 3.0], &[3.0, 3.0, 3.0]).unwrap(); // MAE 0 over 3
        let mut mean = MetricsMean::default();
        mean.add(&a);
        mean.add(&b);
        let m = mean.mean().unwrap();
        assert!((m.mae - 0.5).abs() < 1e-12, "pooled would be 0.25");
        assert_eq!(m.images, 2);
    }

    #[test]
    fn oracle_constant_predicts_the_true_median() {
        // Valid depths 1, 2, 6 (median 2); the 0 and NaN pixels are invalid.
        let m = oracle_constant_metrics(&[1.0, 0.0, 2.0, f32::NAN, 6.0]).unwrap();
        assert_eq!(m.pixels, 3);
        assert!((m.mae - 5.0 / 3.0).abs() < 1e-12 && (m.rel_mae - 5.0 / 9.0).abs() < 1e-12, "{m:?}");
        assert!(oracle_constant_metrics(&[0.0, f32::NAN]).is_none());
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn twice_the_truth_is_abs_rel_one_and_perfect_after_median_scaling() {
        let gt = [1.0, 2.0, 4.0, 8.0, 0.0, f32::NAN];
        let pred: Vec<f32> = gt.iter().map(|g| 2.0 * g).collect();
        let m = relative_metrics(&pred, &gt).unwrap();
        assert_eq!((m.pixels, m.images), (4, 1));
        // |2g − g| / g = 1; (2g − g)² / g = g; the ratio 2 is never < 1.25.
        assert!(close(m.raw.abs_rel, 1.0) && close(m.raw.sq_rel, 15.0 / 4.0), "{m:?}");
        assert!(close(m.raw.rmse, (85.0f64 / 4.0).sqrt()));
        assert_eq!((m.raw.delta_1_25, m.raw.inlier_1_03), (0.0, 0.0));
        assert!(close(m.scale, 0.5));
        let s = &m.median_scaled;
        assert!(s.abs_rel < 1e-12 && s.sq_rel < 1e-12 && s.rmse < 1e-12 && s.delta_1_25 == 1.0 && s.inlier_1_03 == 1.0, "{s:?}");
    }

    #[test]
    fn relative_metrics_by_hand() {
        // gt 1, 2, 4, 5; pred 1.02, 2.4, 3, 5 (the 0 and ∞ gt pixels excluded).
        let gt = [1.0, 2.0, 0.0, 4.0, 5.0, f32::INFINITY];
        let pred = [1.02, 2.4, 9.0, 3.0, 5.0, 1.0];
        let m = relative_metrics(&pred, &gt).unwrap();
        assert_eq!(m.pixels, 4);
        // errors 0.02, 0.4, −1, 0; ratios 1.02, 1.2, 4/3, 1.
        let abs_rel = (0.02 / 1.0 + 0.4 / 2.0 + 1.0 / 4.0 + 0.0) / 4.0;
        let sq_rel = (0.0004 / 1.0 + 0.16 / 2.0 + 1.0 / 4.0 + 0.0) / 4.0;
        let rmse = ((0.0004f64 + 0.16 + 1.0) / 4.0).sqrt();
        assert!((m.raw.abs_rel - abs_rel).abs() < 1e-6 && (m.raw.sq_rel - sq_rel).abs() < 1e-6 && (m.raw.rmse - rmse).abs() < 1e-6, "{m:?}");
        assert_eq!((m.raw.delta_1_25, m.raw.inlier_1_03), (0.75, 0.5));
        // Medians (upper of an even count, as the oracle constant takes):
        // gt {1, 2, 4, 5} → 4, pred {1.02, 2.4, 3, 5} → 3; scale 4/3.
        assert!((m.scale - 4.0 / 3.0).abs() < 1e-6, "{}", m.scale);
    }

    #[test]
    fn relative_metrics_exclude_invalid_truth_and_count_bad_predictions() {
        assert!(relative_metrics(&[1.0, 2.0], &[0.0, f32::NAN]).is_none());
        assert!(RelativeMean::default().mean().is_none());
        // A zero or NaN prediction at a valid pixel is an error, never an inlier.
        let m = relative_metrics(&[0.0, f32::NAN, 2.0], &[2.0, 2.0, 2.0]).unwrap();
        assert!(close(m.raw.delta_1_25, 1.0 / 3.0) && m.raw.abs_rel.is_infinite(), "{m:?}");
        // Mean per image, not pooled.
        let a = relative_metrics(&[2.0], &[1.0]).unwrap(); // abs rel 1 over 1 pixel
        let b = relative_metrics(&[3.0; 3], &[3.0; 3]).unwrap(); // 0 over 3
        let mean = RelativeMean::over([&a, &b]).unwrap();
        assert!(close(mean.raw.abs_rel, 0.5) && mean.images == 2 && mean.pixels == 4);
        let oracle = oracle_constant_relative_metrics(&[1.0, 0.0, 2.0, 6.0]).unwrap();
        assert!(close(oracle.raw.abs_rel, (1.0 + 0.0 + 4.0 / 6.0) / 3.0) && oracle.raw == oracle.median_scaled, "{oracle:?}");
        assert!(relative_table(&[("x".into(), Some(mean)), ("y".into(), None)]).lines().count() == 4);
    }
}
