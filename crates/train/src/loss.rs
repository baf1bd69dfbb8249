//! The gamma-weighted L1 sequence loss (SPEC, "Loss and optimisation").

use burn::tensor::Tensor;
use ramdepth_model::precision::Part;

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
    SequenceLoss::of(depths, gt, gamma).value()
}

/// The sequence loss of a share of a batch, in two parts that add over
/// shares: the loss of the whole batch is Σ sums / Σ items over its shares
/// (data-parallel training on several devices).
#[derive(Clone, Debug)]
pub struct SequenceLoss {
    /// Σ over items with a valid pixel of Σₛ γ^(S−1−s) · their mean error.
    pub sum: Tensor<1>,
    /// The number of items with a valid pixel.
    pub items: Tensor<1>,
}

impl SequenceLoss {
    /// See [`sequence_loss`].
    pub fn of(depths: &[Tensor<4>], gt: Tensor<4>, gamma: f32) -> Self {
        let [b, _, h, w] = gt.dims();
        let gt = Part::Loss.cast(gt);
        let valid = gt.clone().is_finite().bool_and(gt.clone().greater_elem(0.0));
        // Invalid ground truth is replaced by 0 before any arithmetic so that
        // NaN and ±inf never reach the graph.
        let gt = gt.mask_fill(valid.clone().bool_not(), 0.0).reshape([b, h * w]);
        let valid = Part::Loss.cast(valid.float()).reshape([b, h * w]);
        let count = valid.clone().sum_dim(1); // [B, 1]
        let has_pixels = Part::Loss.cast(count.clone().greater_elem(0.0).float());
        let items = has_pixels.clone().sum();
        let weight = (has_pixels / count.clamp_min(1.0)).reshape([b, 1]);
        let s = depths.len();
        let mut sum: Option<Tensor<1>> = None;
        for (i, d) in depths.iter().enumerate() {
            let err = (Part::Loss.cast(d.clone()).reshape([b, h * w]) - gt.clone()).abs() * valid.clone();
            let term = (err.sum_dim(1) * weight.clone()).sum().mul_scalar(gamma.powi((s - 1 - i) as i32));
            sum = Some(match sum {
                Some(t) => t + term,
                None => term,
            });
        }
        Self { sum: sum.expect("at least one prediction"), items }
    }

    /// Σ over the parts, on `device` (in order: the same sums on every run).
    pub fn combine(parts: Vec<SequenceLoss>, device: &burn::tensor::Device) -> Self {
        let mut parts = parts.into_iter().map(|p| (p.sum.to_device(device), p.items.to_device(device)));
        let (mut sum, mut items) = parts.next().expect("at least one part");
        for (s, i) in parts {
            sum = sum + s;
            items = items + i;
        }
        Self { sum, items }
    }

    /// The loss: the mean over items with a valid pixel, 0 where none has.
    pub fn value(self) -> Tensor<1> {
        self.sum.div(self.items.clamp_min(1.0))
    }
}
