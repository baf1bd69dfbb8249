//! The residual encoder (docs/model.md, "Encoders": stem, four stages of two blocks, 1×1 out).
//! Two instances exist: `feature_encoder` for matching features of all views
//! and `reference_encoder` for the GRU's initial state and context.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use crate::batch_norm::BatchNorm2d;
use crate::config::RamDepthConfig;
use crate::layers::conv_k;
use crate::ops::{conv_weights, Activation, ConvWeights, EncoderWeights, Ops, ResidualWeights};

/// conv + BN, the unit of the stem and of each downsample branch.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm2d,
}

impl ConvBn {
    pub fn new(cin: usize, cout: usize, k: usize, stride: usize, cfg: &RamDepthConfig, device: &Device) -> Self {
        Self { conv: conv_k(cin, cout, k, stride, device), bn: BatchNorm2d::new(cout, cfg.bn_epsilon, cfg.bn_momentum, device) }
    }

    pub fn forward(&self, x: Tensor<4>, ops: &Ops) -> Tensor<4> {
        self.bn.after_conv(&self.conv, x, false, ops)
    }

    /// ReLU(BN(conv(x))).
    pub fn forward_relu(&self, x: Tensor<4>, ops: &Ops) -> Tensor<4> {
        self.bn.after_conv(&self.conv, x, true, ops)
    }

    /// The convolution with the BatchNorm folded in, in the kernels' terms.
    pub fn kernel_weights(&self) -> ConvWeights {
        self.bn.folded_into(&self.conv)
    }
}

/// y = ReLU(BN(conv(x))) twice; out = ReLU(shortcut(x) + y).
#[derive(Module, Debug)]
pub struct ResidualBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub conv2: Conv2d,
    pub bn2: BatchNorm2d,
    pub downsample: Option<ConvBn>,
}

impl ResidualBlock {
    fn new(cin: usize, cout: usize, stride: usize, cfg: &RamDepthConfig, device: &Device) -> Self {
        let bn = |c| BatchNorm2d::new(c, cfg.bn_epsilon, cfg.bn_momentum, device);
        Self {
            conv1: conv_k(cin, cout, 3, stride, device),
            bn1: bn(cout),
            conv2: conv_k(cout, cout, 3, 1, device),
            bn2: bn(cout),
            downsample: (stride != 1 || cin != cout).then(|| ConvBn::new(cin, cout, 1, stride, cfg, device)),
        }
    }

    pub fn forward(&self, x: Tensor<4>, ops: &Ops) -> Tensor<4> {
        let y = self.bn1.after_conv(&self.conv1, x.clone(), true, ops);
        let y = self.bn2.after_conv(&self.conv2, y, true, ops);
        let x = match &self.downsample {
            Some(d) => d.forward(x, ops),
            None => x,
        };
        ops.add_relu(x, y)
    }

    /// The block in the channels-last kernels' terms, BatchNorms folded in.
    pub fn kernel_weights(&self) -> ResidualWeights {
        ResidualWeights {
            conv1: self.bn1.folded_into(&self.conv1),
            conv2: self.bn2.folded_into(&self.conv2),
            downsample: self.downsample.as_ref().map(ConvBn::kernel_weights),
        }
    }
}

#[derive(Module, Debug)]
pub struct Encoder {
    pub stem: ConvBn,
    pub stages: Vec<Vec<ResidualBlock>>,
    pub out: Conv2d,
}

/// Strides of the four stages: the output sits at 1/8 resolution.
const STAGE_STRIDES: [usize; 4] = [1, 2, 2, 1];

impl Encoder {
    pub fn new(cfg: &RamDepthConfig, out_dim: usize, device: &Device) -> Self {
        let mut cin = cfg.stem_channels;
        let stages = cfg
            .stage_channels
            .iter()
            .zip(STAGE_STRIDES)
            .map(|(&cout, stride)| {
                let blocks = vec![ResidualBlock::new(cin, cout, stride, cfg, device), ResidualBlock::new(cout, cout, 1, cfg, device)];
                cin = cout;
                blocks
            })
            .collect();
        Self { stem: ConvBn::new(3, cfg.stem_channels, 7, 2, cfg, device), stages, out: conv_k(cin, out_dim, 1, 1, device) }
    }

    /// `[B, 3, H, W]` normalised images → `[B, out_dim, H/8, W/8]`, on the
    /// kernels the seam chooses ([`Ops::encode`] may run the whole encoder
    /// channels-last).
    pub fn encode(&self, images: Tensor<4>, ops: &Ops) -> Tensor<4> {
        ops.encode(images, || self.kernel_weights(), |images| self.forward(images, ops))
    }

    /// The encoder's layers in the channels-last kernels' terms.
    pub fn kernel_weights(&self) -> EncoderWeights {
        EncoderWeights {
            stem: self.stem.kernel_weights(),
            blocks: self.stages.iter().flatten().map(ResidualBlock::kernel_weights).collect(),
            out: conv_weights(&self.out, None),
        }
    }

    /// [`Self::encode`] in the model's own layers.
    pub fn forward(&self, images: Tensor<4>, ops: &Ops) -> Tensor<4> {
        let mut x = self.stem.forward_relu(images, ops);
        for block in self.stages.iter().flatten() {
            x = block.forward(x, ops);
        }
        ops.conv(&self.out, x, Activation::Identity)
    }
}
