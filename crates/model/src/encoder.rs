//! The residual encoder (SPEC: stem, four stages of two blocks, 1×1 out).
//! Two instances exist: `feature_encoder` for matching features of all views
//! and `reference_encoder` for the GRU's initial state and context.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::batch_norm::BatchNorm2d;
use crate::config::RamDepthConfig;
use crate::layers::{add_relu, conv_bn_forward, conv_forward, conv_k, explicit_padding, fold_batch_norm};
use crate::onednn::{self, Activation, Geometry, Layout};
use crate::onednn_conv::ELEMENTWISE_CHUNK;
use crate::shifted_conv::{f32s, read_flex};

/// conv + BN, the unit of the stem and of each downsample branch.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm2d,
}

impl ConvBn {
    pub fn new(cin: usize, cout: usize, k: usize, stride: usize, cfg: &RamDepthConfig, device: &Device) -> Self {
        Self {
            conv: conv_k(cin, cout, k, stride, device),
            bn: BatchNorm2d::new(cout, cfg.bn_epsilon, cfg.bn_momentum, device),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv_bn_forward(&self.conv, &self.bn, false, x)
    }

    /// ReLU(BN(conv(x))), the normalisation and ReLU in one pass where it can.
    pub fn forward_relu(&self, x: Tensor<4>) -> Tensor<4> {
        conv_bn_forward(&self.conv, &self.bn, true, x)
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

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = conv_bn_forward(&self.conv1, &self.bn1, true, x.clone());
        let y = conv_bn_forward(&self.conv2, &self.bn2, true, y);
        let x = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        add_relu(x, y)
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
                let blocks = vec![
                    ResidualBlock::new(cin, cout, stride, cfg, device),
                    ResidualBlock::new(cout, cout, 1, cfg, device),
                ];
                cin = cout;
                blocks
            })
            .collect();
        Self {
            stem: ConvBn::new(3, cfg.stem_channels, 7, 2, cfg, device),
            stages,
            out: conv_k(cin, out_dim, 1, 1, device),
        }
    }

    /// `[B, 3, H, W]` normalised images → `[B, out_dim, H/8, W/8]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        if let Some(y) = self.forward_channels_last(&images) {
            return y;
        }
        let mut x = self.stem.forward_relu(images);
        for block in self.stages.iter().flatten() {
            x = block.forward(x);
        }
        conv_forward(&self.out, x)
    }

    /// Inference on flex with oneDNN: the maps stay channels-last (NHWC,
    /// the layout oneDNN's kernels pick for these convolutions) from the
    /// stem to `out`, each BatchNorm folded into its convolution. The
    /// reorders to and from NCHW around each convolution cost half as much
    /// again as the convolution on the large early maps (BENCHMARKS.md,
    /// "Ninth session"). None where it does not apply.
    fn forward_channels_last(&self, images: &Tensor<4>) -> Option<Tensor<4>> {
        let device = images.device();
        if device.is_autodiff() || device != Device::flex() || images.dtype() != DType::F32 || !onednn::available() {
            return None;
        }
        let images = read_flex(images.clone());
        let (mut x, mut dims) = conv_layouts(&self.stem.conv, Some(&self.stem.bn), f32s(&images), images_dims(&images), Layout::Nchw, true, Layout::Nhwc)?;
        for block in self.stages.iter().flatten() {
            let (y, y_dims) = conv_layouts(&block.conv1, Some(&block.bn1), &x, dims, Layout::Nhwc, true, Layout::Nhwc)?;
            let (mut y, y_dims) = conv_layouts(&block.conv2, Some(&block.bn2), &y, y_dims, Layout::Nhwc, true, Layout::Nhwc)?;
            let shortcut = match &block.downsample {
                Some(d) => conv_layouts(&d.conv, Some(&d.bn), &x, dims, Layout::Nhwc, false, Layout::Nhwc)?.0,
                None => x,
            };
            // ReLU(shortcut + y): element-wise, the same in any layout both share.
            y.par_chunks_mut(ELEMENTWISE_CHUNK).zip(shortcut.par_chunks(ELEMENTWISE_CHUNK)).for_each(|(y, s)| {
                y.iter_mut().zip(s).for_each(|(y, &s)| *y = (*y + s).max(0.0));
            });
            (x, dims) = (y, y_dims);
        }
        let (out, out_dims) = conv_layouts(&self.out, None, &x, dims, Layout::Nhwc, false, Layout::Nchw)?;
        Some(Tensor::from_data(TensorData::new(out, out_dims), &device))
    }
}

fn images_dims(t: &burn_flex::FlexTensor) -> [usize; 4] {
    t.layout().shape().dims::<4>()
}

/// One convolution (BatchNorm folded in, ReLU post-op if `relu`) of `x`
/// (`dims`, in layout `input`) by oneDNN, its output in layout `output`.
fn conv_layouts(
    conv: &Conv2d,
    bn: Option<&BatchNorm2d>,
    x: &[f32],
    dims: [usize; 4],
    input: Layout,
    relu: bool,
    output: Layout,
) -> Option<(Vec<f32>, [usize; 4])> {
    let (weight, bias) = match bn {
        Some(bn) => fold_batch_norm(conv, bn),
        None => {
            let w = read_flex(conv.weight.val());
            let b = conv.bias.as_ref().map(|b| f32s(&read_flex(b.val())).to_vec()).unwrap_or_else(|| vec![0.0; conv.weight.dims()[0]]);
            (f32s(&w).to_vec(), b)
        }
    };
    let g = Geometry { input: dims, weight: conv.weight.dims(), stride: conv.stride, padding: explicit_padding(conv), dilation: conv.dilation };
    let activation = if relu { Activation::Relu } else { Activation::Identity };
    let out = onednn::forward_in_layouts(&g, x, input, &weight, Some(&bias), activation, output)?;
    Some((out, g.output()))
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::test_util::{onednn_loaded, randomise_batch_norm};

    /// The encoder with its maps kept channels-last through oneDNN against
    /// the same encoder on burn's own operations (oneDNN suspended), with
    /// BatchNorm statistics far from their initial values, for the paper
    /// and the tiny config: within 1e-4 of max(1, |value|) per element.
    #[test]
    fn channels_last_encoder_matches_the_plain_one() {
        if !onednn_loaded() {
            return;
        }
        let device = Device::flex();
        for (cfg, out) in [(RamDepthConfig::paper(), 256), (RamDepthConfig::tiny(), 16)] {
            let mut encoder = Encoder::new(&cfg, out, &device);
            randomise_batch_norm(&mut encoder.stem.bn);
            for block in encoder.stages.iter_mut().flatten() {
                randomise_batch_norm(&mut block.bn1);
                randomise_batch_norm(&mut block.bn2);
                if let Some(d) = &mut block.downsample {
                    randomise_batch_norm(&mut d.bn);
                }
            }
            let images = Tensor::<4>::random([2, 3, 48, 64], Distribution::Normal(0.0, 1.0), &device);
            let nhwc = encoder.forward_channels_last(&images).expect("flex inference with oneDNN");
            let plain = onednn::without(|| encoder.forward(images));
            assert_eq!(nhwc.dims(), [2, out, 6, 8]);
            let err = ((nhwc - plain.clone()).abs() / plain.abs().clamp_min(1.0)).max().into_scalar::<f32>();
            assert!(err < 1e-4, "channels-last encoder ({out} features) differs by {err}");
        }
        // Training (autodiff) keeps the plain path.
        let device = device.autodiff();
        let trained = Encoder::new(&RamDepthConfig::paper(), 256, &device);
        assert!(trained.forward_channels_last(&Tensor::zeros([1, 3, 16, 16], &device)).is_none());
    }
}
