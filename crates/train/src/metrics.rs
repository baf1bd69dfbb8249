//! RAMDepth's evaluation metrics: per image over valid pixels (gt > 0 and
//! finite), MAE, RMSE and the fraction of pixels with |pred − gt| > τ for
//! τ ∈ {1, 2, 3, 4, 8}; then the mean over images (not pooled over pixels).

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
}
