//! ×8 upsampling of the 1/8 depth (docs/model.md, iteration step 6).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::softmax;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, PadMode};
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::geometry::SCALE;
use crate::layers::conv_k;
use crate::ops::{Activation, Ops, Split};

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
        Self { conv0: conv_k(cin, cfg.upsample_dim, 3, 1, device), conv1: conv_k(cfg.upsample_dim, 9 * SCALE * SCALE, 1, 1, device) }
    }

    /// conv0 split by input channels: conv0(h ‖ ref) = conv0ₕ(h) +
    /// conv0ᵣ(ref), and no iteration changes ref (the raw reference-encoder
    /// output), so its part, with the bias, is computed once per forward:
    /// two thirds of conv0, the largest convolution of an iteration.
    pub fn reference_response(&self, reference: Tensor<4>, ops: &Ops) -> Split {
        let cin = self.conv0.weight.dims()[1];
        ops.split(&[&self.conv0], cin - reference.dims()[1]..cin, reference)
    }

    /// `depth` `[B, 1, h, w]`, `hidden` the GRU state, `reference` the
    /// reference output's response ([`Self::reference_response`]) →
    /// `[B, 1, 8h, 8w]`.
    pub fn forward(&self, depth: Tensor<4>, hidden: Tensor<4>, reference: &Split, ops: &Ops) -> Tensor<4> {
        let mask = ops.conv(&self.conv1, ops.conv_split(reference, hidden, Activation::Relu), Activation::Identity);
        ops.convex_combination(mask, depth, MASK_SCALE, |mask, depth| convex_combination_composed(mask.mul_scalar(MASK_SCALE), depth))
    }
}

/// The mask's logits are 0.25 · conv1(·) (docs/model.md).
const MASK_SCALE: f32 = 0.25;

/// The combination of burn's operations, for every backend:
/// `mask` (the logits) `[B, 9·64, h, w]`, `depth` `[B, 1, h, w]` → `[B, 1, 8h, 8w]`.
pub fn convex_combination_composed(mask: Tensor<4>, depth: Tensor<4>) -> Tensor<4> {
    let [b, _, h, w] = depth.dims();
    let s = SCALE;
    // channel k·64 + 8a + b → [B, k, a·8+b, h, w], softmax over k
    let mask = softmax(mask.reshape([b, 9, s * s, h, w]), 1);
    let padded = depth.pad([(1, 1), (1, 1)], PadMode::Constant(0.0));
    let neighbours: Vec<Tensor<4>> = (0..9).map(|k| padded.clone().slice_dim(2, k / 3..k / 3 + h).slice_dim(3, k % 3..k % 3 + w)).collect();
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

// The convex-combination kernel upsamples by the model's factor.
const _: () = assert!(SCALE == ramdepth_kernels::convex_grad::SCALE);
