//! Small building blocks shared by the model's parts.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Slice, Tensor};

use crate::onednn_conv;
use crate::shifted_conv::{self, conv2d_shifted};
use crate::shifted_conv_grad::{self, conv2d_shifted_autodiff};

/// A biased convolution with "same" padding for odd kernels (k/2 each side).
pub fn conv(
    channels_in: usize,
    channels_out: usize,
    kernel: [usize; 2],
    stride: usize,
    device: &Device,
) -> Conv2d {
    let (ph, pw) = (kernel[0] / 2, kernel[1] / 2);
    Conv2dConfig::new([channels_in, channels_out], kernel)
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(ph, pw, ph, pw))
        .init(device)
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

/// `conv.forward(x)`: on flex every convolution through oneDNN where it is
/// installed ([`onednn_conv`]); otherwise stride-1 convolutions through
/// [`shifted_conv`] (inference) or [`shifted_conv_grad`] (training), and
/// elsewhere 1×1 convolutions (any stride, no padding) as a matrix product
/// `[C_out, C_in] · [C_in, H·W]`.
///
/// Same result as burn's convolution up to the order of the sums. burn-flex
/// runs a strided 1×1 through its generic im2col path, and under autodiff
/// every convolution's backward through `conv_transpose` and a convolution
/// with the output gradient as its kernel; the matmul's backward is two
/// matmuls, and it keeps only the input it would keep anyway. Other larger
/// kernels stay with burn: as a matmul they would keep the k²-times larger
/// im2col matrix for the backward.
pub fn conv_forward(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [kh, kw] = conv.kernel_size;
    let weight = conv.weight.val();
    if onednn_conv::applies(&x, &weight, conv.groups) {
        let bias = conv.bias.as_ref().map(|b| b.val());
        if let Some(y) = onednn_conv::conv2d(x.clone(), weight.clone(), bias, conv.stride, explicit_padding(conv), conv.dilation) {
            return y;
        }
    }
    if shifted_conv::applies(&x, &weight, conv.stride, conv.dilation, conv.groups) {
        return conv2d_shifted(x, weight, conv.bias.as_ref().map(|b| b.val()), explicit_padding(conv));
    }
    if let Some(bias) = &conv.bias {
        let padding = explicit_padding(conv);
        if shifted_conv_grad::applies(&x, &weight, conv.stride, conv.dilation, conv.groups, padding) {
            return conv2d_shifted_autodiff(x, weight, bias.val(), padding);
        }
    }
    let unpadded = matches!(conv.padding, PaddingConfig2d::Valid | PaddingConfig2d::Explicit(0, 0, 0, 0));
    if kh != 1 || kw != 1 || !unpadded || conv.groups != 1 {
        if !needs_wide_weight_gradient(&weight, &x) {
            return conv.forward(x);
        }
        let options = ConvOptions::new_with_padding(conv.stride, explicit_padding(conv), conv.dilation, conv.groups);
        return conv2d_wide(x, weight, conv.bias.as_ref().map(|b| b.val()), options);
    }
    let [sh, sw] = conv.stride;
    let x = if sh != 1 || sw != 1 {
        let [_, _, h, w] = x.dims();
        x.slice([
            Slice::from(..),
            Slice::from(..),
            Slice::new(0, Some(h as isize), sh as isize),
            Slice::new(0, Some(w as isize), sw as isize),
        ])
    } else {
        x
    };
    let [b, cin, h, w] = x.dims();
    let cout = weight.dims()[0];
    let out = weight.reshape([1, cout, cin]).matmul(x.reshape([b, cin, h * w]));
    let out = match &conv.bias {
        Some(bias) => out + bias.val().reshape([1, cout, 1]),
        None => out,
    };
    out.reshape([b, cout, h, w])
}

/// Several convolutions of the same input and geometry (kernel, stride,
/// padding; biased) run as one, their output channels concatenated in order:
/// one im2col and one larger GEMM instead of one each.
pub fn fused_conv_forward(convs: &[&Conv2d], x: Tensor<4>) -> Tensor<4> {
    let first = convs[0];
    let PaddingConfig2d::Explicit(top, left, bottom, right) = first.padding else {
        panic!("fused convolutions need explicit padding");
    };
    for c in convs {
        assert!(
            c.kernel_size == first.kernel_size
                && c.stride == first.stride
                && c.dilation == first.dilation
                && c.groups == 1
                && c.padding == first.padding
                && c.bias.is_some(),
            "fused convolutions must share their geometry"
        );
    }
    let weight = Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0);
    let bias = Tensor::cat(convs.iter().map(|c| c.bias.as_ref().expect("biased").val()).collect(), 0);
    let padding = [(top, bottom), (left, right)];
    if onednn_conv::applies(&x, &weight, 1) {
        if let Some(y) = onednn_conv::conv2d(x.clone(), weight.clone(), Some(bias.clone()), first.stride, padding, first.dilation) {
            return y;
        }
    }
    if shifted_conv::applies(&x, &weight, first.stride, first.dilation, 1) {
        return conv2d_shifted(x, weight, Some(bias), padding);
    }
    if shifted_conv_grad::applies(&x, &weight, first.stride, first.dilation, 1, padding) {
        return conv2d_shifted_autodiff(x, weight, bias, padding);
    }
    let options = ConvOptions::new_with_padding(first.stride, [(top, bottom), (left, right)], first.dilation, 1);
    if needs_wide_weight_gradient(&weight, &x) {
        return conv2d_wide(x, weight, Some(bias), options);
    }
    conv2d(x, weight, Some(bias), options)
}

/// Output channels below which burn-flex computes a weight gradient by its
/// direct small-channel convolution: burn takes the weight gradient as a
/// convolution of the input (batch as channels) with the output gradient as
/// the kernel, and flex runs that directly when the batch is at most 4 and
/// the output channels at most 16. With a whole feature map as the "kernel"
/// and a 3×3 output, that loop is tens of times slower than its im2col GEMM
/// (43 % of the tiny model's training step).
const FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT: usize = 16;
const FLEX_DIRECT_WEIGHT_GRAD_MAX_BATCH: usize = 4;

fn needs_wide_weight_gradient(weight: &Tensor<4>, x: &Tensor<4>) -> bool {
    weight.is_require_grad()
        && weight.dims()[0] <= FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT
        && x.dims()[0] <= FLEX_DIRECT_WEIGHT_GRAD_MAX_BATCH
}

/// A convolution whose weight gets zero rows up to 17 output channels, the
/// extra outputs sliced off: the same values and gradients, with the
/// weight gradient on flex's GEMM path (see above). Only under autodiff.
fn conv2d_wide(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, options: ConvOptions<2>) -> Tensor<4> {
    let [cout, cin, kh, kw] = weight.dims();
    let extra = FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT + 1 - cout;
    let device = weight.device();
    let weight = Tensor::cat(vec![weight, Tensor::zeros([extra, cin, kh, kw], &device)], 0);
    let bias = bias.map(|b| Tensor::cat(vec![b, Tensor::zeros([extra], &device)], 0));
    conv2d(x, weight, bias, options).slice_dim(1, 0..cout)
}

pub(crate) fn explicit_padding(conv: &Conv2d) -> [(usize, usize); 2] {
    match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => [(top, bottom), (left, right)],
        PaddingConfig2d::Valid => [(0, 0), (0, 0)],
        ref other => panic!("convolution padding {other:?}: the model uses explicit padding"),
    }
}
