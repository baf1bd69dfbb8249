//! Building the model's convolutions.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::Device;

/// A biased convolution with "same" padding for odd kernels (k/2 each side).
pub fn conv(channels_in: usize, channels_out: usize, kernel: [usize; 2], stride: usize, device: &Device) -> Conv2d {
    let (ph, pw) = (kernel[0] / 2, kernel[1] / 2);
    Conv2dConfig::new([channels_in, channels_out], kernel).with_stride([stride, stride]).with_padding(PaddingConfig2d::Explicit(ph, pw, ph, pw)).init(device)
}

/// Square-kernel shorthand for [`conv`].
pub fn conv_k(channels_in: usize, channels_out: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    conv(channels_in, channels_out, [k, k], stride, device)
}

/// `conv` with every bias set to `value` (unchanged for `None`).
pub fn constant_bias(mut conv: Conv2d, value: Option<f64>) -> Conv2d {
    if let Some(v) = value {
        conv.bias = conv.bias.map(|b| Param::from_tensor(b.val().zeros_like().add_scalar(v)));
    }
    conv
}
