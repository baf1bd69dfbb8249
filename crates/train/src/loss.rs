//! The gamma-weighted L1 sequence loss (SPEC, "Loss and optimisation").

use burn::tensor::{FloatDType, Tensor};

/// L = Σₛ γ^(S−1−s) · mean over valid pixels |D_gt − Dˢ|.
///
/// `depths`: the S upsampled predictions `[B, 1, H, W]`; `gt`: `[B, 1, H, W]`,
/// valid where finite and > 0. The mean is taken per batch item and averaged
/// over the items that have a valid pixel: an item with none contributes
/// nothing, and a batch with none gives a loss of 0 (never NaN).
///
/// Computed in f32 whatever the run's precision: pixel counts and sums
/// over a whole image do not fit a 16-bit float's mantissa.
pub fn sequence_loss(depths: &[Tensor<4>], gt: Tensor<4>, gamma: f32) -> Tensor<1> {
    let [b, _, h, w] = gt.dims();
    let gt = gt.cast(FloatDType::F32);
    let valid = gt.clone().is_finite().bool_and(gt.clone().greater_elem(0.0));
    // Invalid ground truth is replaced by 0 before any arithmetic so that NaN
    // and ±inf never reach the graph.
    let gt = gt.mask_fill(valid.clone().bool_not(), 0.0).reshape([b, h * w]);
    let valid = valid.float().cast(FloatDType::F32).reshape([b, h * w]);
    let count = valid.clone().sum_dim(1); // [B, 1]
    let has_pixels = count.clone().greater_elem(0.0).float().cast(FloatDType::F32);
    let items = has_pixels.clone().sum().clamp_min(1.0);
    let weight = (has_pixels / count.clamp_min(1.0)).reshape([b, 1]);
    let s = depths.len();
    let mut total: Option<Tensor<1>> = None;
    for (i, d) in depths.iter().enumerate() {
        let err = (d.clone().cast(FloatDType::F32).reshape([b, h * w]) - gt.clone()).abs() * valid.clone();
        let per_item = err.sum_dim(1) * weight.clone();
        let term = per_item.sum().div(items.clone()).mul_scalar(gamma.powi((s - 1 - i) as i32));
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    total.expect("at least one prediction")
}
