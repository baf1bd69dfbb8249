//! Θ: learned offsets of the 9×9 sampling grid (docs/model.md, iteration step 2).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::encoder::ConvBn;
use crate::layers::conv_k;
use crate::ops::{conv_weights, Activation, ConvWeights, Ops, Split};

#[derive(Module, Debug)]
pub struct OffsetHead {
    /// 3×3 conv + BN over context ‖ hidden ‖ D.
    pub conv: ConvBn,
    /// 1×1 conv → 2Z channels (x, y per sample).
    pub out: Conv2d,
}

impl OffsetHead {
    pub fn new(cfg: &RamDepthConfig, device: &Device) -> Self {
        let cin = cfg.context_dim + cfg.hidden_dim + 1;
        Self { conv: ConvBn::new(cin, cfg.offset_dim, 3, 1, cfg, device), out: conv_k(cfg.offset_dim, 2 * cfg.samples(), 1, 1, device) }
    }

    /// The context's share of the first convolution (its input is
    /// `context ‖ hidden ‖ D`), once per forward.
    pub fn context_share(&self, context: Tensor<4>, ops: &Ops) -> Split {
        let c = context.dims()[1];
        ops.split(&[&self.conv.conv], 0..c, context)
    }

    /// Θ from the hidden state and the depth, the context's share given.
    pub fn forward(&self, context: &Split, hidden: Tensor<4>, depth: Tensor<4>, ops: &Ops) -> Tensor<4> {
        let y = ops.conv_split(context, Tensor::cat(vec![hidden, depth], 1), Activation::Identity);
        ops.conv(&self.out, self.conv.bn.forward(y, true, ops), Activation::Identity)
    }

    /// Both layers in the kernels' terms, the BatchNorm folded in.
    pub fn kernel_weights(&self) -> [ConvWeights; 2] {
        [self.conv.kernel_weights(), conv_weights(&self.out, None)]
    }
}
