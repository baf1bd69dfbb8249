//! The shifted convolution of [`crate::shifted_conv`] for training on flex:
//! an `Autodiff<Flex>` operation with its own backward.
//!
//! Why: burn takes a convolution's input gradient through `conv_transpose`
//! (a col2im scatter) and its weight gradient as a convolution with the
//! output gradient as the kernel; with burn's forward that is most of a
//! training step (BENCHMARKS.md, "Kernels and profiles"). Here all three are
//! GEMMs over shifted views, as in the forward:
//! - the input gradient is the stride-1 convolution of the output gradient
//!   with the weights transposed and flipped, padded k − 1 − p each side;
//! - the weight gradient of tap (i, j) is one GEMM of the output gradient
//!   (pixel-major on the padded width, its extra columns zero) with the
//!   padded input shifted by i·W_padded + j, the pixels split between the
//!   threads;
//! - the bias gradient is the output gradient summed per channel.
//!
//! It keeps the input and the weight for the backward, as burn's does.

use std::cell::RefCell;

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::flex::{contiguous, f32s};
use crate::shifted_conv::{conv_parts, gemm_accumulate, pad_planes, Part, MIN_CHANNELS_IN};

/// Whether [`conv2d_shifted_autodiff`] takes a convolution of this weight
/// shape: stride and dilation 1, one group, a kernel larger than 1×1 (the
/// seam runs those as a matmul), padding below the kernel size, enough input
/// channels. (It is for f32 training on flex: the caller's choice.)
pub fn takes(weight: [usize; 4], stride: [usize; 2], dilation: [usize; 2], groups: usize, padding: [(usize, usize); 2]) -> bool {
    let [_, cin, kh, kw] = weight;
    let [(top, bottom), (left, right)] = padding;
    stride == [1, 1] && dilation == [1, 1] && groups == 1 && cin >= MIN_CHANNELS_IN && kh * kw > 1 && top.max(bottom) < kh && left.max(right) < kw
}

type Backend = Autodiff<Flex, NoCheckpointing>;

/// `[B, C_in, H, W]` ⊛ `[C_out, C_in, k_h, k_w]` + bias with padding
/// `[(top, bottom), (left, right)]`, stride 1, differentiable in all three.
/// Call only where it [`takes`] the weight, on flex with autodiff.
pub fn conv2d_shifted_autodiff(x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>, padding: [(usize, usize); 2]) -> Tensor<4> {
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (x, weight) = (primitive(x), primitive(weight));
    let bias = bias.try_into_primitive::<Backend>().expect("an autodiff flex tensor");
    let prep = ShiftedConvBackward.prepare::<NoCheckpointing>([x.node(), weight.node(), bias.node()]).compute_bound().stateful();
    let (x, weight, bias) = (contiguous(x.into_primitive()), contiguous(weight.into_primitive()), contiguous(bias.into_primitive()));
    let [b, cin, h, w] = x.layout().shape().dims::<4>();
    let weight_shape = weight.layout().shape().dims::<4>();
    let (out, shape) = conv_parts(&[Part::whole(f32s(&x), cin, h * w)], [b, h, w], f32s(&weight), &weight_shape, Some(f32s(&bias)), padding);
    let out = FlexTensor::from_data(TensorData::new(out, shape));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(Saved { x, weight, padding }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Backend>(out)
}

#[derive(Debug)]
struct ShiftedConvBackward;

#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    weight: FlexTensor,
    padding: [(usize, usize); 2],
}

impl Backward<Flex, 3> for ShiftedConvBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let dy = contiguous(grads.consume::<Flex>(&ops.node));
        let Saved { x, weight, padding } = ops.state;
        let [b, cin, h, w] = x.layout().shape().dims::<4>();
        let [cout, _, kh, kw] = weight.layout().shape().dims::<4>();
        let [_, _, ho, wo] = dy.layout().shape().dims::<4>();
        let (dy, x, weight) = (f32s(&dy), f32s(&x), f32s(&weight));
        let tensor = |data: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(data, shape));
        if let Some(node) = node_x {
            let dx = input_grad(dy, [b, cout, ho, wo], weight, [cout, cin, kh, kw], padding);
            grads.register::<Flex>(node.id, tensor(dx, vec![b, cin, h, w]));
        }
        if let Some(node) = node_weight {
            let dw = weight_grad(x, [b, cin, h, w], dy, [cout, ho, wo], [kh, kw], padding);
            grads.register::<Flex>(node.id, tensor(dw, vec![cout, cin, kh, kw]));
        }
        if let Some(node) = node_bias {
            let db = (0..cout).map(|o| (0..b).map(|n| dy[(n * cout + o) * ho * wo..][..ho * wo].iter().sum::<f32>()).sum()).collect();
            grads.register::<Flex>(node.id, tensor(db, vec![cout]));
        }
    }
}

/// dX = dY ⊛ W̃ with W̃[c][o][i][j] = W[o][c][k_h − 1 − i][k_w − 1 − j], padded
/// k − 1 − p on each side, which brings the output back to the input's size.
fn input_grad(
    dy: &[f32],
    [b, cout, ho, wo]: [usize; 4],
    weight: &[f32],
    [_, cin, kh, kw]: [usize; 4],
    [(top, bottom), (left, right)]: [(usize, usize); 2],
) -> Vec<f32> {
    let taps = kh * kw;
    let mut flipped = vec![0f32; weight.len()];
    for o in 0..cout {
        for c in 0..cin {
            for t in 0..taps {
                flipped[(c * cout + o) * taps + taps - 1 - t] = weight[(o * cin + c) * taps + t];
            }
        }
    }
    let padding = [(kh - 1 - top, kh - 1 - bottom), (kw - 1 - left, kw - 1 - right)];
    conv_parts(&[Part::whole(dy, cout, ho * wo)], [b, ho, wo], &flipped, &[cin, cout, kh, kw], None, padding).0
}

/// dW[o][c][i][j] = Σ_n Σ_pixels dY[n][o][p] · X_padded[n][c][p + i·W_padded + j].
///
/// dY is laid out pixel-major on the padded width (zeros in its extra
/// columns), so that each tap is a plain column-major GEMM; each thread sums
/// its share of the pixels into its own `[taps, C_in, C_out]` buffer. The
/// buffers are kept between calls: fresh ones cost as much in page faults
/// as the GEMMs at the 1/8 grid (BENCHMARKS.md, "Kernels and profiles").
fn weight_grad(
    x: &[f32],
    [b, cin, h, w]: [usize; 4],
    dy: &[f32],
    [cout, ho, wo]: [usize; 3],
    [kh, kw]: [usize; 2],
    [(top, bottom), (left, right)]: [(usize, usize); 2],
) -> Vec<f32> {
    let (hp, wp) = (h + top + bottom, w + left + right);
    assert!(ho == hp - kh + 1 && wo == wp - kw + 1, "output gradient {ho}×{wo} does not fit the input {h}×{w}");
    let (taps, plane, q) = (kh * kw, hp * wp, ho * wp);
    let size = cout * cin * taps;
    let chunk = q.div_ceil(rayon::current_num_threads()).max(1);
    with_scratch(|Scratch { padded, dy_t, partial }| {
        // `kw` extra zeros: the last channel's last taps read past its plane.
        padded.resize(cin * plane + kw, 0.0);
        padded[cin * plane..].fill(0.0);
        dy_t.resize(q * cout, 0.0);
        partial.resize_with(q.div_ceil(chunk), Vec::new);
        for acc in partial.iter_mut() {
            acc.clear();
            acc.resize(size, 0.0);
        }
        for n in 0..b {
            pad_planes(&mut padded[..cin * plane], &x[n * cin * h * w..][..cin * h * w], [h, w], [hp, wp], [top, left]);
            let dy = &dy[n * cout * ho * wo..][..cout * ho * wo];
            dy_t.par_chunks_exact_mut(wp * cout).enumerate().for_each(|(y, rows)| {
                rows[wo * cout..].fill(0.0);
                for o in 0..cout {
                    for (x, v) in dy[(o * ho + y) * wo..][..wo].iter().enumerate() {
                        rows[x * cout + o] = *v;
                    }
                }
            });
            let (padded, dy_t) = (&*padded, &*dy_t);
            partial.par_iter_mut().enumerate().for_each(|(c, acc)| {
                let pixels = c * chunk..((c + 1) * chunk).min(q);
                for t in 0..taps {
                    let shift = (t / kw) * wp + t % kw;
                    // SAFETY: pixel + shift < (ho + kh − 1)·wp + kw − 1 ≤ plane + kw
                    // for every channel's plane; pixels < q rows of `dy_t`.
                    unsafe {
                        gemm_accumulate(
                            [cout, cin, pixels.len()],
                            (acc.as_mut_ptr().add(t * cin * cout), cout as isize, 1),
                            (dy_t.as_ptr().add(pixels.start * cout), cout as isize, 1),
                            (padded.as_ptr().add(pixels.start + shift), plane as isize, 1),
                        );
                    }
                }
            });
        }
        // Sum the threads' buffers, then transpose into burn's
        // `[C_out, C_in, taps]` layout, `BLOCK` output channels at a time so
        // that the reads stay contiguous.
        let (sum, rest) = partial.split_first_mut().expect("at least one chunk");
        for acc in rest.iter() {
            sum.iter_mut().zip(acc).for_each(|(a, b)| *a += b);
        }
        const BLOCK: usize = 16;
        let mut dw = vec![0f32; size];
        let sum = &*sum;
        dw.par_chunks_mut(BLOCK * cin * taps).enumerate().for_each(|(block, rows)| {
            let o0 = block * BLOCK;
            let n = rows.len() / (cin * taps);
            for c in 0..cin {
                for t in 0..taps {
                    for (k, v) in sum[(t * cin + c) * cout + o0..][..n].iter().enumerate() {
                        rows[(k * cin + c) * taps + t] = *v;
                    }
                }
            }
        });
        dw
    })
}

#[derive(Default)]
struct Scratch {
    padded: Vec<f32>,
    dy_t: Vec<f32>,
    partial: Vec<Vec<f32>>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// This thread's scratch buffers, or fresh ones where they are in use.
fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => f(&mut scratch),
        Err(_) => f(&mut Scratch::default()),
    })
}

#[cfg(test)]
mod tests {
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    use burn::tensor::{Device, Distribution, Tensor};

    use super::*;
    use crate::shifted_conv::TEST_GEOMETRIES;
    use crate::test_util::relative_l2 as rel;

    /// Output and all three gradients against burn's convolution on the same
    /// autodiff device: output within 1e-4 of max(1, |value|) per element,
    /// gradients within 1e-5 relative L2 (sums of up to ~10⁴ products in
    /// another order).
    fn check(b: usize, cin: usize, cout: usize, h: usize, w: usize, kernel: [usize; 2], padding: [(usize, usize); 2]) {
        let device = Device::flex().autodiff();
        let leaf = |shape: [usize; 4], std| Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device).require_grad();
        let x = leaf([b, cin, h, w], 1.0);
        let weight = leaf([cout, cin, kernel[0], kernel[1]], 0.1);
        let bias = Tensor::<1>::random([cout], Distribution::Normal(0.0, 1.0), &device).require_grad();
        assert!(takes(weight.dims(), [1, 1], [1, 1], 1, padding), "{cin}→{cout} {kernel:?} should take the shifted path");
        let (oh, ow) = (h + padding[0].0 + padding[0].1 - kernel[0] + 1, w + padding[1].0 + padding[1].1 - kernel[1] + 1);
        // A fixed random output gradient: the loss is Σ g·y.
        let g = Tensor::<4>::random([b, cout, oh, ow], Distribution::Normal(0.0, 1.0), &device);

        let ours = conv2d_shifted_autodiff(x.clone(), weight.clone(), bias.clone(), padding);
        let grads_ours = (ours.clone() * g.clone()).sum().backward();
        let reference = conv2d(x.clone(), weight.clone(), Some(bias.clone()), ConvOptions::new_with_padding([1, 1], padding, [1, 1], 1));
        let grads_ref = (reference.clone() * g).sum().backward();

        assert_eq!(ours.dims(), reference.dims());
        let scale = reference.clone().abs().clamp_min(1.0);
        let err = ((ours - reference).abs() / scale).max().into_scalar::<f32>();
        assert!(err < 1e-4, "{kernel:?} {padding:?}: output error {err}");
        let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
        let dx = rel(grad(&x, &grads_ours), grad(&x, &grads_ref));
        let dw = rel(grad(&weight, &grads_ours), grad(&weight, &grads_ref));
        let db = rel(bias.grad(&grads_ours).unwrap().reshape([1, 1, 1, cout]), bias.grad(&grads_ref).unwrap().reshape([1, 1, 1, cout]));
        assert!(dx < 1e-5 && dw < 1e-5 && db < 1e-5, "{kernel:?} {padding:?}: gradient errors x {dx}, weight {dw}, bias {db}");
    }

    #[test]
    fn matches_burn_with_gradients_on_every_test_geometry() {
        // 1×1 kernels stay with the matmul path (see `takes`).
        for &(b, cin, cout, h, w, kernel, padding) in TEST_GEOMETRIES.iter().filter(|g| g.5 != [1, 1]) {
            check(b, cin, cout, h, w, kernel, padding);
        }
        check(2, 16, 5, 7, 9, [3, 3], [(1, 1), (1, 1)]);
    }

    #[test]
    fn only_a_frozen_input_gets_no_gradient() {
        // An input that needs no gradient (the images) gets none; the weight still does.
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::random([1, 16, 5, 5], Distribution::Normal(0.0, 1.0), &device);
        let weight = Tensor::<4>::random([4, 16, 3, 3], Distribution::Normal(0.0, 0.1), &device).require_grad();
        let bias = Tensor::<1>::zeros([4], &device).require_grad();
        let grads = conv2d_shifted_autodiff(x.clone(), weight.clone(), bias, [(1, 1), (1, 1)]).sum().backward();
        assert!(x.grad(&grads).is_none());
        let dw = weight.grad(&grads).expect("a weight gradient");
        assert!(dw.abs().sum().into_scalar::<f32>() > 0.0);
    }

    #[test]
    fn takes_stride_one_kernels_larger_than_one_by_one() {
        let same = [(1, 1), (1, 1)];
        assert!(takes([8, 32, 3, 3], [1, 1], [1, 1], 1, same));
        assert!(!takes([8, 32, 3, 3], [2, 2], [1, 1], 1, same), "strided");
        assert!(!takes([8, 32, 1, 1], [1, 1], [1, 1], 1, [(0, 0), (0, 0)]), "1×1");
        assert!(!takes([8, 32, 3, 3], [1, 1], [1, 1], 1, [(3, 3), (1, 1)]), "padding past the kernel");
        assert!(!takes([8, 8, 3, 3], [1, 1], [1, 1], 1, same), "too few channels");
    }
}
