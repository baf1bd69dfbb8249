//! The precision policy: which float type each part of the network
//! computes in, written once and used on every device.
//!
//! burn 0.22 has no autocast. A run's precision (`precision = "bf16"`) is
//! its device's float type, the type of every tensor made there, and the
//! learned layers compute in it. The weights are the exception: they are
//! kept in f32 (master weights, as mixed-precision training keeps them)
//! and cast to the features' type where they are used, so the gradients
//! that reach them, the optimiser's moments and each update are f32. A
//! bf16 weight would swallow any update below 1/256 of its size, most of
//! AdamW's steps at the paper's learning rates. What else needs more than
//! a 16-bit mantissa stays in f32 too: pixel coordinates and flat indices
//! (bf16 holds integers only up to 256), the depth that the iterations
//! accumulate, the keyframe scores and the loss, whose sums run over whole
//! images.
//!
//! | part | type |
//! |---|---|
//! | convolutions, GRU gates, activations, BatchNorm, the correlation volume and the values looked up in it | the run's precision |
//! | weights, BatchNorm's running statistics, gradients of the weights, optimiser state | f32 |
//! | geometry: rays, poses, intrinsics, projection, the epipolar frame | f32 |
//! | the lookup's coordinates, bilinear weights and indices | f32 |
//! | the depth state and the upsampled predictions | f32 |
//! | keyframe scores | f32 |
//! | the loss | f32 |

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{DType, Device, FloatDType, Tensor};

/// A part of the network, as the policy tells their types apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Convolutions, GRU gates, activations, BatchNorm, the correlation
    /// volume and the values looked up in it: what the network learns.
    Features,
    /// Rays, poses, intrinsics, the projection and the epipolar frame.
    Geometry,
    /// The correlation lookup's coordinates, bilinear weights and indices.
    Lookup,
    /// The depth the iterations accumulate and the predictions.
    Depth,
    /// The keyframe scores.
    Scores,
    /// The sequence loss.
    Loss,
}

impl Part {
    /// The type of this part on a device whose float type is `precision`.
    pub fn dtype(self, precision: FloatDType) -> FloatDType {
        match self {
            Part::Features => precision,
            Part::Geometry | Part::Lookup | Part::Depth | Part::Scores | Part::Loss => FloatDType::F32,
        }
    }

    /// `tensor` in this part's type on its device.
    pub fn cast<const D: usize>(self, tensor: Tensor<D>) -> Tensor<D> {
        let precision = precision_of(&tensor.device());
        tensor.cast(self.dtype(precision))
    }
}

/// `tensor` in the type of `like` (burn returns it unchanged where it has
/// that type already): how the operations meet f32 weights with features
/// of the run's type.
pub fn like<const D: usize, const E: usize>(tensor: Tensor<D>, like: &Tensor<E>) -> Tensor<D> {
    tensor.cast(FloatDType::from(like.dtype()))
}

/// `module` with its weights and running statistics in f32 (the master
/// weights), whatever type they were made or stored in; a no-op on f32.
/// Every model the crate makes or loads passes through it.
pub fn master_weights<M: Module>(module: M) -> M {
    struct ToF32;
    impl ModuleMapper for ToF32 {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| {
                if t.dtype() == DType::F32 {
                    return t;
                }
                // A leaf again: the cast of a parameter is not itself one.
                let grad = t.is_require_grad();
                t.cast(FloatDType::F32).detach().set_require_grad(grad)
            })
        }
    }
    module.map(&mut ToF32)
}

/// The float type of a device (its run's precision).
pub fn precision_of(device: &Device) -> FloatDType {
    device.settings().float_dtype
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_learned_features_follow_the_run() {
        for precision in [FloatDType::F32, FloatDType::BF16, FloatDType::F16] {
            assert_eq!(Part::Features.dtype(precision), precision);
            for part in [Part::Geometry, Part::Lookup, Part::Depth, Part::Scores, Part::Loss] {
                assert_eq!(part.dtype(precision), FloatDType::F32, "{part:?} in {precision:?}");
            }
        }
    }
}
