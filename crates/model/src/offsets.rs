//! Θ: learned offsets of the 9×9 sampling grid (SPEC, iteration step 2).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::encoder::ConvBn;
use crate::layers::{conv_forward, conv_k, InvariantSplit};
use crate::onednn::Activation;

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
        Self {
            conv: ConvBn::new(cin, cfg.offset_dim, 3, 1, cfg, device),
            out: conv_k(cfg.offset_dim, 2 * cfg.samples(), 1, 1, device),
        }
    }

    pub fn forward(&self, context: Tensor<4>, hidden: Tensor<4>, depth: Tensor<4>) -> Tensor<4> {
        let x = Tensor::cat(vec![context, hidden, depth], 1);
        conv_forward(&self.out, self.conv.forward_relu(x))
    }

    /// The context's share of the first convolution (its input is
    /// `context ‖ hidden ‖ D`), for [`Self::forward_split`]: half of it.
    pub fn context_share(&self, context: Tensor<4>) -> InvariantSplit {
        let c = context.dims()[1];
        InvariantSplit::new(&[&self.conv.conv], 0..c, context)
    }

    /// [`Self::forward`] with the context's share given.
    pub fn forward_split(&self, context: &InvariantSplit, hidden: Tensor<4>, depth: Tensor<4>) -> Tensor<4> {
        let y = context.forward(Tensor::cat(vec![hidden, depth], 1), Activation::Identity);
        conv_forward(&self.out, self.conv.bn.forward_relu(y))
    }
}
