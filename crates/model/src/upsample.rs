//! ×8 upsampling of the 1/8 depth (SPEC, iteration step 6).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::softmax;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, PadMode};
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::convex_grad::{self, convex_combination};
use crate::geometry::SCALE;
use crate::layers::{conv_forward, conv_k, InvariantSplit};
use crate::onednn::Activation;

/// Convex upsampling: each full-resolution pixel is a softmax-weighted
/// combination of the 3×3 low-resolution neighbourhood.
#[derive(Module, Debug)]
pub struct ConvexUpsampler {
    pub conv0: Conv2d,
    pub conv1: Conv2d,
}

impl ConvexUpsampler {
    pub fn new(cfg: &RamDepthConfig, device: &Device) -> Self {
        let cin = cfg.hidden_dim + cfg.reference_dim();
        Self {
            conv0: conv_k(cin, cfg.upsample_dim, 3, 1, device),
            conv1: conv_k(cfg.upsample_dim, 9 * SCALE * SCALE, 1, 1, device),
        }
    }

    /// `depth` `[B, 1, h, w]`, `hidden` the GRU state, `reference` the raw
    /// reference-encoder output → `[B, 1, 8h, 8w]`.
    pub fn forward(&self, depth: Tensor<4>, hidden: Tensor<4>, reference: Tensor<4>) -> Tensor<4> {
        self.forward_with(depth, hidden, &self.reference_response(reference))
    }

    /// conv0 split by input channels (its response to the reference-encoder
    /// output, with its bias, computed here): conv0(h ‖ ref) = conv0ₕ(h) +
    /// conv0ᵣ(ref), and no iteration changes ref, so a forward that upsamples
    /// every iteration (training) computes this part once instead of once
    /// per iteration: two thirds of conv0, the largest convolution of an
    /// iteration, forward and backward.
    pub fn reference_response(&self, reference: Tensor<4>) -> InvariantSplit {
        let cin = self.conv0.weight.dims()[1];
        InvariantSplit::new(&[&self.conv0], cin - reference.dims()[1]..cin, reference)
    }

    /// [`Self::forward`] with conv0 split ([`Self::reference_response`]).
    pub fn forward_with(&self, depth: Tensor<4>, hidden: Tensor<4>, reference: &InvariantSplit) -> Tensor<4> {
        let mask = conv_forward(&self.conv1, reference.forward(hidden, Activation::Relu));
        if convex_grad::applies(&mask, &depth) {
            return convex_combination(mask, depth, MASK_SCALE);
        }
        convex_combination_composed(mask.mul_scalar(MASK_SCALE), depth)
    }
}

/// The mask's logits are 0.25 · conv1(·) (SPEC).
const MASK_SCALE: f32 = 0.25;

/// The combination of burn's operations, for every backend:
/// `mask` (the logits) `[B, 9·64, h, w]`, `depth` `[B, 1, h, w]` → `[B, 1, 8h, 8w]`.
pub fn convex_combination_composed(mask: Tensor<4>, depth: Tensor<4>) -> Tensor<4> {
    let [b, _, h, w] = depth.dims();
    let s = SCALE;
    // channel k·64 + 8a + b → [B, k, a·8+b, h, w], softmax over k
    let mask = softmax(mask.reshape([b, 9, s * s, h, w]), 1);
    let padded = depth.pad([(1, 1), (1, 1)], PadMode::Constant(0.0));
    let neighbours: Vec<Tensor<4>> = (0..9)
        .map(|k| padded.clone().slice_dim(2, k / 3..k / 3 + h).slice_dim(3, k % 3..k % 3 + w))
        .collect();
    let neighbours = Tensor::cat(neighbours, 1).reshape([b, 9, 1, h, w]);
    let up: Tensor<5> = (mask * neighbours).sum_dim(1).reshape([b, s, s, h, w]);
    // [B, a, b, y, x] → [B, y, a, x, b] → [B, 1, 8h, 8w]
    up.permute([0, 3, 1, 4, 2]).reshape([b, 1, h * s, w * s])
}

/// The `convex_upsampling = false` ablation: bilinear ×8 (align corners).
pub fn bilinear_upsample(depth: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = depth.dims();
    let mut options = InterpolateOptions::new(InterpolateMode::Bilinear);
    options.align_corners = true;
    options.output_size = Some([h * SCALE, w * SCALE]);
    interpolate(depth, options)
}

#[cfg(test)]
mod tests {
    use burn::tensor::activation::relu;
    use burn::tensor::Distribution;

    use super::*;
    use crate::test_util::relative_l2;

    /// The one-loop combination (flex) against burn's composition on the
    /// same device, with logits spread over ±10 and depths of both signs,
    /// on two images with edges: the depth within 1e-5 of max(1, |v|), and
    /// under autodiff the gradients of the mask and the depth within 1e-5
    /// relative L2.
    #[test]
    fn one_loop_combination_matches_the_composed_one() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let (h, w) = (5, 7);
            let leaf = |shape: [usize; 4], std: f64| {
                let t = Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device);
                if device.is_autodiff() { t.require_grad() } else { t }
            };
            let mask = leaf([2, 9 * SCALE * SCALE, h, w], 10.0);
            let depth = leaf([2, 1, h, w], 2.0);
            assert!(convex_grad::applies(&mask, &depth));
            let ours = convex_combination(mask.clone(), depth.clone(), MASK_SCALE);
            let composed = convex_combination_composed(mask.clone().mul_scalar(MASK_SCALE), depth.clone());
            assert_eq!(ours.dims(), [2, 1, SCALE * h, SCALE * w]);
            let err = ((ours.clone() - composed.clone()).abs() / composed.clone().abs().clamp_min(1.0)).max().into_scalar::<f32>();
            assert!(err < 1e-5, "{device:?}: the combinations differ by {err}");
            if device.is_autodiff() {
                let g = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
                let (go, gc) = ((ours * g.clone()).sum().backward(), (composed * g).sum().backward());
                for (what, t) in [("mask", mask), ("depth", depth)] {
                    let err = relative_l2(t.grad(&go).expect("a gradient"), t.grad(&gc).expect("a gradient"));
                    assert!(err < 1e-5, "gradient of the {what} differs by {err}");
                }
            }
        }
    }

    /// conv0 split into its hidden and reference parts equals conv0 of the
    /// concatenation (SPEC), with and without the ReLU after it (oneDNN's
    /// sum and ReLU post-ops on flex where loaded), on flex and ndarray,
    /// within 1e-5 of max(1, |v|); under autodiff, with the reference part
    /// shared by three iterations as in training, the gradients of conv0's
    /// weight and bias and of both inputs within 1e-5 relative L2.
    #[test]
    fn split_conv0_equals_the_concatenation() {
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        for device in [Device::flex(), ndarray.clone(), Device::flex().autodiff(), ndarray.autodiff()] {
            let cfg = RamDepthConfig::tiny();
            let up = ConvexUpsampler::new(&cfg, &device);
            let random = |c: usize| {
                let t = Tensor::<4>::random([2, c, 5, 7], Distribution::Normal(0.0, 1.0), &device);
                if device.is_autodiff() { t.require_grad() } else { t }
            };
            let reference = random(cfg.reference_dim());
            let hidden: Vec<Tensor<4>> = (0..3).map(|_| random(cfg.hidden_dim)).collect();
            for activation in [Activation::Identity, Activation::Relu] {
                let direct: Vec<Tensor<4>> = hidden.iter().map(|h| conv_forward(&up.conv0, Tensor::cat(vec![h.clone(), reference.clone()], 1))).collect();
                let direct: Vec<Tensor<4>> = direct.into_iter().map(|y| if activation == Activation::Relu { relu(y) } else { y }).collect();
                let shared = up.reference_response(reference.clone());
                let split: Vec<Tensor<4>> = hidden.iter().map(|h| shared.forward(h.clone(), activation)).collect();
                for (d, s) in direct.iter().zip(&split) {
                    let err = ((s.clone() - d.clone()).abs() / d.clone().abs().clamp_min(1.0)).max().into_scalar::<f32>();
                    assert!(err < 1e-5, "{device:?} {activation:?}: split conv0 differs by {err}");
                }
                if !device.is_autodiff() {
                    continue;
                }
                // A fixed random weighting of the outputs as the loss.
                let g = Tensor::<4>::random(direct[0].dims(), Distribution::Normal(0.0, 1.0), &device);
                let loss = |ys: Vec<Tensor<4>>| ys.into_iter().map(|y| (y * g.clone()).sum()).reduce(|a, b| a + b).unwrap();
                let (gd, gs) = (loss(direct).backward(), loss(split).backward());
                let weight = up.conv0.weight.val();
                let bias = up.conv0.bias.as_ref().unwrap().val();
                let pairs = [
                    ("weight", relative_l2(weight.grad(&gs).unwrap(), weight.grad(&gd).unwrap())),
                    ("bias", relative_l2(bias.grad(&gs).unwrap(), bias.grad(&gd).unwrap())),
                    ("reference", relative_l2(reference.grad(&gs).unwrap(), reference.grad(&gd).unwrap())),
                    ("hidden", relative_l2(hidden[1].grad(&gs).unwrap(), hidden[1].grad(&gd).unwrap())),
                ];
                for (what, err) in pairs {
                    assert!(err < 1e-5, "{device:?} {activation:?}: gradient of {what} differs by {err}");
                }
            }
        }
    }
}
