//! Small building blocks shared by the model's parts.

use std::ops::Range;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::{DType, Device, Slice, Tensor};
use burn_flex::Flex;
use rayon::prelude::*;

use crate::batch_norm::BatchNorm2d;
use crate::onednn_conv::{self, Activation, ELEMENTWISE_CHUNK};
use crate::shifted_conv::{f32s, read_flex};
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
        if let Some(y) = onednn_conv::conv2d(x.clone(), weight.clone(), bias, conv.stride, explicit_padding(conv), conv.dilation, Activation::Identity) {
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

/// ReLU(conv(x)): on flex with oneDNN the ReLU is a post-op of its kernel,
/// without a pass of its own (in training too, [`onednn_conv::conv2d`]).
pub fn conv_relu_forward(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if onednn_conv::applies(&x, &conv.weight.val(), conv.groups) {
        let bias = conv.bias.as_ref().map(|b| b.val());
        let padding = explicit_padding(conv);
        if let Some(y) = onednn_conv::conv2d(x.clone(), conv.weight.val(), bias, conv.stride, padding, conv.dilation, Activation::Relu) {
            return y;
        }
    }
    relu(conv_forward(conv, x))
}

/// BN(conv(x)), then a ReLU if `then_relu`. In inference on flex with
/// oneDNN the BatchNorm is folded into the convolution (weights scaled by
/// γ/√(var + ε) per output channel, the shift in the bias) and the ReLU is
/// a post-op of oneDNN's kernel: one pass over the output instead of
/// three. Otherwise [`conv_forward`] and [`BatchNorm2d`].
pub fn conv_bn_forward(conv: &Conv2d, bn: &BatchNorm2d, then_relu: bool, x: Tensor<4>) -> Tensor<4> {
    if !x.device().is_autodiff() && onednn_conv::applies(&x, &conv.weight.val(), conv.groups) {
        let (weight, bias) = fold_batch_norm(conv, bn);
        let activation = if then_relu { Activation::Relu } else { Activation::Identity };
        let padding = explicit_padding(conv);
        let y = onednn_conv::conv2d_activated(x.clone(), &weight, conv.weight.dims(), &bias, conv.stride, padding, conv.dilation, activation);
        if let Some(y) = y {
            return y;
        }
    }
    let y = conv_forward(conv, x);
    if then_relu { bn.forward_relu(y) } else { bn.forward(y) }
}

/// The weight and bias of one convolution equal to BN(conv(·)) with the
/// running statistics: each output channel's weights scaled by
/// γ/√(var + ε), the shift folded into the bias.
pub fn fold_batch_norm(conv: &Conv2d, bn: &BatchNorm2d) -> (Vec<f32>, Vec<f32>) {
    let weight = read_flex(conv.weight.val().to_device(&Device::flex()));
    let w = f32s(&weight);
    let (a, d) = bn.inference_affine();
    let per_out = w.len() / a.len();
    let folded = w.iter().enumerate().map(|(i, &v)| v * a[i / per_out]).collect();
    let bias = match &conv.bias {
        Some(b) => f32s(&read_flex(b.val().to_device(&Device::flex()))).iter().zip(&a).zip(&d).map(|((b, a), d)| a * b + d).collect(),
        None => d,
    };
    (folded, bias)
}

/// ReLU(x + y), the residual join. In inference on flex one parallel pass
/// into y's buffer (burn makes two passes and two fresh maps, each as large
/// as a stage's whole activation).
pub fn add_relu(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    let flex_f32 = |t: &Tensor<4>| !t.device().is_autodiff() && t.device() == Device::flex() && t.dtype() == DType::F32;
    if !(flex_f32(&x) && flex_f32(&y) && x.dims() == y.dims()) {
        return relu(x + y);
    }
    let x = read_flex(x);
    let mut y = read_flex(y);
    let ys: &mut [f32] = y.storage_mut();
    ys.par_chunks_mut(ELEMENTWISE_CHUNK).zip(f32s(&x).par_chunks(ELEMENTWISE_CHUNK)).for_each(|(y, x)| {
        y.iter_mut().zip(x).for_each(|(y, &x)| *y = (*y + x).max(0.0));
    });
    Tensor::<4>::from_primitive::<Flex>(y)
}

/// Several convolutions of the same input and geometry (kernel, stride,
/// padding; biased) run as one, their output channels concatenated in order:
/// one im2col and one larger GEMM instead of one each.
pub fn fused_conv_forward(convs: &[&Conv2d], x: Tensor<4>) -> Tensor<4> {
    fused_conv_then(convs, x, Activation::Identity)
}

/// [`fused_conv_forward`] followed by `activation`: on flex with oneDNN a
/// post-op of its kernel, with or without autodiff; elsewhere burn's
/// activation.
pub fn fused_conv_then(convs: &[&Conv2d], x: Tensor<4>, activation: Activation) -> Tensor<4> {
    let (weight, bias, first) = stacked(convs);
    let (stride, padding, dilation) = (first.stride, explicit_padding(first), first.dilation);
    if activation != Activation::Identity && onednn_conv::applies(&x, &weight, 1) {
        if let Some(y) = onednn_conv::conv2d(x.clone(), weight.clone(), Some(bias.clone()), stride, padding, dilation, activation) {
            return y;
        }
    }
    activate(conv_tensors(x, weight, bias, stride, padding, dilation), activation)
}

/// Convolutions over a channel concatenation of which the part `part` (the
/// context, the reference-encoder output) is the same in every iteration,
/// split by input channels: conv(x) = conv(rest) + conv(part) with the
/// weights split the same way, the second (with the biases) computed once
/// per forward ([`InvariantSplit::new`]), and the rest's
/// weights sliced out once, so that under autodiff each iteration neither
/// slices the weights again nor keeps more than the smaller convolution.
#[derive(Clone, Debug)]
pub struct InvariantSplit {
    /// The weights over the other input channels, in their order.
    rest_weight: Tensor<4>,
    zero_bias: Tensor<1>,
    /// The part's response, with the biases.
    share: Tensor<4>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
}

impl InvariantSplit {
    /// `convs` stacked as in [`fused_conv_forward`]; `x_part` holds the input
    /// channels `part`.
    pub fn new(convs: &[&Conv2d], part: Range<usize>, x_part: Tensor<4>) -> Self {
        let (weight, bias, first) = stacked(convs);
        let cin = weight.dims()[1];
        let padding = explicit_padding(first);
        let share = conv_tensors(x_part, weight.clone().slice_dim(1, part.clone()), bias.clone(), first.stride, padding, first.dilation);
        let pieces: Vec<Tensor<4>> =
            [0..part.start, part.end..cin].into_iter().filter(|r| !r.is_empty()).map(|r| weight.clone().slice_dim(1, r)).collect();
        let rest_weight = if pieces.len() == 1 { pieces.into_iter().next().expect("one piece") } else { Tensor::cat(pieces, 1) };
        Self { rest_weight, zero_bias: bias.zeros_like(), share, stride: first.stride, padding, dilation: first.dilation }
    }

    /// activation(conv(rest ‖ part)) from the other input channels `rest`
    /// (in their order): on flex with oneDNN the share is added and the
    /// activation applied inside its kernel, with or without autodiff.
    pub fn forward(&self, rest: Tensor<4>, activation: Activation) -> Tensor<4> {
        let (w, b) = (self.rest_weight.clone(), self.zero_bias.clone());
        if onednn_conv::applies(&rest, &w, 1) {
            let y = onednn_conv::conv2d_plus_then(rest.clone(), w.clone(), b.clone(), self.share.clone(), self.stride, self.padding, self.dilation, activation);
            if let Some(y) = y {
                return y;
            }
        }
        activate(conv_tensors(rest, w, b, self.stride, self.padding, self.dilation) + self.share.clone(), activation)
    }
}

fn activate(y: Tensor<4>, activation: Activation) -> Tensor<4> {
    match activation {
        Activation::Identity => y,
        Activation::Relu => relu(y),
        Activation::Sigmoid => sigmoid(y),
        Activation::Tanh => tanh(y),
    }
}

/// The weights and biases of `convs` stacked by output channel, and the first
/// (whose geometry they all share).
fn stacked<'a>(convs: &[&'a Conv2d]) -> (Tensor<4>, Tensor<1>, &'a Conv2d) {
    let first = convs[0];
    for c in convs {
        assert!(
            c.kernel_size == first.kernel_size && c.stride == first.stride && c.dilation == first.dilation && c.groups == 1 && c.padding == first.padding,
            "stacked convolutions must share their geometry"
        );
    }
    let bias = |c: &Conv2d| c.bias.as_ref().expect("a biased convolution").val();
    if convs.len() == 1 {
        return (first.weight.val(), bias(first), first);
    }
    let weight = Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0);
    (weight, Tensor::cat(convs.iter().map(|c| bias(c)).collect(), 0), first)
}

/// A convolution of `x` by the given weight and bias tensors (one group),
/// on the fastest path that takes it, as [`conv_forward`] does for a layer.
pub fn conv_tensors(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
) -> Tensor<4> {
    if onednn_conv::applies(&x, &weight, 1) {
        if let Some(y) = onednn_conv::conv2d(x.clone(), weight.clone(), Some(bias.clone()), stride, padding, dilation, Activation::Identity) {
            return y;
        }
    }
    if shifted_conv::applies(&x, &weight, stride, dilation, 1) {
        return conv2d_shifted(x, weight, Some(bias), padding);
    }
    if shifted_conv_grad::applies(&x, &weight, stride, dilation, 1, padding) {
        return conv2d_shifted_autodiff(x, weight, bias, padding);
    }
    let options = ConvOptions::new_with_padding(stride, padding, dilation, 1);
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

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::test_util::randomise_batch_norm;

    fn max_scaled_error(a: Tensor<4>, r: Tensor<4>) -> f32 {
        ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>()
    }

    /// The folded BatchNorm (and its ReLU post-op) against the convolution
    /// followed by the BatchNorm layer, within 1e-4 of max(1, |value|),
    /// with running statistics far from the initial ones; on flex (oneDNN
    /// where loaded) and on ndarray (never folded).
    #[test]
    fn folded_batch_norm_matches_conv_then_batch_norm() {
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        for device in [Device::flex(), ndarray] {
            let c = 12;
            let conv = conv_k(5, c, 3, 2, &device);
            let mut bn = BatchNorm2d::new(c, 1e-5, 0.1, &device);
            randomise_batch_norm(&mut bn);
            let x = Tensor::<4>::random([2, 5, 11, 14], Distribution::Normal(0.0, 1.0), &device);
            let reference = bn.forward(conv.forward(x.clone()));
            assert!(max_scaled_error(conv_bn_forward(&conv, &bn, false, x.clone()), reference.clone()) < 1e-4, "{device:?}");
            assert!(max_scaled_error(conv_bn_forward(&conv, &bn, true, x.clone()), relu(reference)) < 1e-4, "{device:?} with ReLU");
            assert!(max_scaled_error(conv_relu_forward(&conv, x.clone()), relu(conv.forward(x))) < 1e-4, "{device:?} conv + ReLU");
        }
    }

    /// The one-pass residual join equals relu(x + y) exactly, and leaves a
    /// y that is still shared untouched.
    #[test]
    fn add_relu_matches_burn_and_respects_shared_inputs() {
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 3, 40, 50], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<4>::random([2, 3, 40, 50], Distribution::Normal(0.0, 1.0), &device);
        let kept = y.clone();
        let before = kept.clone().into_data();
        let ours = add_relu(x.clone(), y.clone());
        assert_eq!(ours.clone().into_data(), relu(x + y).into_data());
        assert_eq!(kept.into_data(), before);
        // Under autodiff it stays differentiable.
        let device = device.autodiff();
        let x = Tensor::<4>::random([1, 2, 3, 4], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let grads = add_relu(x.clone(), Tensor::ones([1, 2, 3, 4], &device)).sum().backward();
        assert!(x.grad(&grads).is_some());
    }
}
