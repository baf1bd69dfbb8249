//! Pose normalisation (docs/model.md, "Inputs and conventions"): the network sees
//! translations divided by s = mean ‖t‖ over the sources and its depth is
//! scaled back by s, so its output is equivariant to the scene's scale.

use burn::tensor::{Tensor, TensorData};

use crate::model::{Prediction, RamDepth, Views};

/// s per batch item: the mean translation norm over the sources. A batch
/// item whose sources all sit on the reference (s = 0) keeps s = 1.
pub fn pose_scales(poses: &Tensor<4>) -> Vec<f32> {
    let [b, n, _, _] = poses.dims();
    let p = poses.try_to_vec_as::<f32>().expect("f32 poses");
    (0..b)
        .map(|bi| {
            let s: f32 = (0..n)
                .map(|i| {
                    let m = &p[(bi * n + i) * 16..][..16];
                    (m[3] * m[3] + m[7] * m[7] + m[11] * m[11]).sqrt()
                })
                .sum::<f32>()
                / n as f32;
            if s > 0.0 && s.is_finite() {
                s
            } else {
                1.0
            }
        })
        .collect()
}

/// `[B, 1, 1, 1]` tensor of per-item factors, for scaling depth maps.
pub fn per_item(values: &[f32], like: &Tensor<4>) -> Tensor<4> {
    Tensor::from_data(TensorData::new(values.to_vec(), [values.len(), 1, 1, 1]), &like.device())
}

/// Divides every translation by its batch item's scale.
pub fn normalize_poses(poses: Tensor<4>, scales: &[f32]) -> Tensor<4> {
    let b = poses.dims()[0];
    let mut factors = vec![1f32; b * 16];
    for (bi, s) in scales.iter().enumerate() {
        for r in 0..3 {
            factors[bi * 16 + 4 * r + 3] = 1.0 / s;
        }
    }
    let factors = Tensor::<4>::from_data(TensorData::new(factors, [b, 1, 4, 4]), &poses.device());
    poses * factors
}

impl RamDepth {
    /// Inference with pose normalisation: depth comes back in the scene's units.
    pub fn infer_normalized(&self, views: &Views, iterations: usize) -> Prediction {
        let scales = pose_scales(&views.poses);
        let normalized = Views { poses: normalize_poses(views.poses.clone(), &scales), cameras: None, ..views.clone() };
        let mut prediction = self.infer(&normalized, iterations);
        let factor = per_item(&scales, &prediction.depth_low);
        prediction.depths = prediction.depths.into_iter().map(|d| d * factor.clone()).collect();
        prediction.depth_low = prediction.depth_low * factor;
        prediction
    }
}
