//! burn convolutions on flex run by [`crate::onednn`]: for inference a plain
//! call, for training an `Autodiff<Flex>` operation whose backward is
//! oneDNN's backward-data and backward-weights primitives.
//!
//! It keeps the input and the weight for the backward, as burn's own
//! convolution does. A following ReLU, σ or tanh can be part of the
//! operation ([`conv2d`]): oneDNN applies it in its kernel, and the
//! backward takes its derivative from the kept output (ReLU: y > 0,
//! σ: y(1 − y), tanh: 1 − y²), which burn's activation would have kept
//! anyway. That saves the activation's own passes, forward and backward,
//! over maps that burn-flex runs on one thread (BENCHMARKS.md, "Kernels and
//! profiles").

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_autodiff::NodeId;
use burn_flex::{Flex, FlexTensor};

use rayon::prelude::*;

use crate::flex::{contiguous, f32s, read_flex, ELEMENTWISE_CHUNK};
pub use crate::onednn::Activation;
use crate::onednn::{self, Epilogue, Geometry, Layout};

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The convolution followed by `activation` (applied inside oneDNN's
/// kernel), for inference (f32 on flex without autodiff), or None where
/// oneDNN has no kernel for its geometry.
pub fn conv2d(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
    activation: Activation,
) -> Option<Tensor<4>> {
    let g = Geometry { input: x.dims(), weight: weight.dims(), stride, padding, dilation };
    let device = x.device();
    let (x, weight, bias) = (read_flex(x), read_flex(weight), bias.map(read_flex));
    let out = onednn::forward_activated(&g, f32s(&x), f32s(&weight), bias.as_ref().map(f32s), activation)?;
    Some(Tensor::from_data(TensorData::new(out, g.output()), &device))
}

/// [`conv2d`] for training: f32 on flex with autodiff, differentiable in
/// the input, the weight and the bias.
pub fn conv2d_training(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
    activation: Activation,
) -> Option<Tensor<4>> {
    let g = Geometry { input: x.dims(), weight: weight.dims(), stride, padding, dilation };
    conv2d_autodiff(x, weight, bias, None, g, activation)
}

/// activation(conv(x) + `addend`), `addend` of the output's shape, the sum
/// and the activation inside oneDNN's kernel (its sum post-op), for
/// inference. For a convolution over a concatenation whose other part's
/// response is the same in every iteration (the model's context split).
/// None where oneDNN does not take it.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_plus_then(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    addend: Tensor<4>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
    activation: Activation,
) -> Option<Tensor<4>> {
    let g = Geometry { input: x.dims(), weight: weight.dims(), stride, padding, dilation };
    assert_eq!(addend.dims(), g.output(), "an addend of another shape than the convolution's output");
    let device = x.device();
    let (x, weight, bias, addend) = (read_flex(x), read_flex(weight), read_flex(bias), read_flex(addend));
    let mut out = f32s(&addend).to_vec();
    onednn::forward_into(&g, f32s(&x), Layout::Nchw, f32s(&weight), f32s(&bias), activation, Layout::Nchw, &mut out, true)?;
    Some(Tensor::from_data(TensorData::new(out, g.output()), &device))
}

/// [`conv2d_plus_then`] for training (f32 on flex with autodiff): `addend`
/// gets the gradient before the activation.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_plus_then_training(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    addend: Tensor<4>,
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
    activation: Activation,
) -> Option<Tensor<4>> {
    let g = Geometry { input: x.dims(), weight: weight.dims(), stride, padding, dilation };
    assert_eq!(addend.dims(), g.output(), "an addend of another shape than the convolution's output");
    conv2d_autodiff(x, weight, bias, Some(addend), g, activation)
}

/// Inference only (not autodiff): the convolution followed by
/// `activation`, applied inside oneDNN's kernel. The weight and bias are
/// plain f32 values (e.g. with a BatchNorm folded in). None where oneDNN
/// does not take it.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_activated(
    x: Tensor<4>,
    weight: &[f32],
    weight_shape: [usize; 4],
    bias: &[f32],
    stride: [usize; 2],
    padding: [(usize, usize); 2],
    dilation: [usize; 2],
    activation: Activation,
) -> Option<Tensor<4>> {
    let g = Geometry { input: x.dims(), weight: weight_shape, stride, padding, dilation };
    let device = x.device();
    let x = read_flex(x);
    let out = onednn::forward_activated(&g, f32s(&x), weight, Some(bias), activation)?;
    Some(Tensor::from_data(TensorData::new(out, g.output()), &device))
}

fn conv2d_autodiff(x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>, addend: Option<Tensor<4>>, g: Geometry, activation: Activation) -> Option<Tensor<4>> {
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (x, weight) = (primitive(x), primitive(weight));
    let bias = bias.try_into_primitive::<Backend>().expect("an autodiff flex tensor");
    let addend = addend.map(primitive);
    let epilogue = Epilogue { activation, accumulate: addend.is_some() };
    // Three parents, or four with the addend: two operations of one backward.
    let prep = match &addend {
        None => Prep::Three(OneDnnConvBackward.prepare::<NoCheckpointing>([x.node(), weight.node(), bias.node()]).compute_bound().stateful()),
        Some(a) => Prep::Four(OneDnnConvPlusBackward.prepare::<NoCheckpointing>([x.node(), weight.node(), bias.node(), a.node()]).compute_bound().stateful()),
    };
    let (x, weight, bias) = (contiguous(x.into_primitive()), contiguous(weight.into_primitive()), contiguous(bias.into_primitive()));
    let addend = addend.map(|a| contiguous(a.into_primitive()));
    let out = onednn::forward_training(&g, f32s(&x), f32s(&weight), f32s(&bias), activation, addend.as_ref().map(f32s))?;
    let out = FlexTensor::from_data(TensorData::new(out, g.output()));
    let saved = |out: &FlexTensor| Saved { x, weight, geometry: g, epilogue, output: (activation != Activation::Identity).then(|| out.clone()) };
    let out = match prep {
        Prep::Three(OpsKind::Tracked(prep)) => prep.finish(saved(&out), out),
        Prep::Four(OpsKind::Tracked(prep)) => prep.finish(saved(&out), out),
        Prep::Three(OpsKind::UnTracked(prep)) => prep.finish(out),
        Prep::Four(OpsKind::UnTracked(prep)) => prep.finish(out),
    };
    Some(Tensor::from_primitive::<Backend>(out))
}

enum Prep {
    Three(OpsKind<OneDnnConvBackward, Flex, Saved, NoCheckpointing, 3>),
    Four(OpsKind<OneDnnConvPlusBackward, Flex, Saved, NoCheckpointing, 4>),
}

#[derive(Debug)]
struct OneDnnConvBackward;

/// The same with the addend as a fourth parent.
#[derive(Debug)]
struct OneDnnConvPlusBackward;

#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    weight: FlexTensor,
    geometry: Geometry,
    epilogue: Epilogue,
    /// The activated output, for the activation's derivative.
    output: Option<FlexTensor>,
}

/// dY ← dY · f′ where f′ is the activation's derivative written through its
/// output y, in one parallel pass.
fn through_activation(dy: &mut [f32], y: &[f32], activation: Activation) {
    let derivative: fn(f32) -> f32 = match activation {
        Activation::Identity => return,
        Activation::Relu => |y| if y > 0.0 { 1.0 } else { 0.0 },
        Activation::Sigmoid => |y| y * (1.0 - y),
        Activation::Tanh => |y| 1.0 - y * y,
    };
    dy.par_chunks_mut(ELEMENTWISE_CHUNK).zip(y.par_chunks(ELEMENTWISE_CHUNK)).for_each(|(d, y)| {
        d.iter_mut().zip(y).for_each(|(d, &y)| *d *= derivative(y));
    });
}

impl Backward<Flex, 3> for OneDnnConvBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        convolution_backward(ops.state, dy, ops.parents.map(|n| n.map(|n| n.id)), grads);
    }
}

impl Backward<Flex, 4> for OneDnnConvPlusBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_weight, node_bias, node_addend] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let ids = [node_x, node_weight, node_bias].map(|n| n.map(|n| n.id));
        let dy = convolution_backward(ops.state, dy, ids, grads);
        if let Some(node) = node_addend {
            grads.register::<Flex>(node.id, dy);
        }
    }
}

/// Registers the gradients of the input, weight and bias from the output's
/// `dy`, and returns the gradient before the activation.
fn convolution_backward(state: Saved, dy: FlexTensor, [id_x, id_weight, id_bias]: [Option<NodeId>; 3], grads: &mut Gradients) -> FlexTensor {
    let Saved { x, weight, geometry: g, epilogue, output } = state;
    let activation = epilogue.activation;
    let mut dy = contiguous(dy);
    if let Some(y) = &output {
        let (y, n) = (f32s(y), g.output().iter().product::<usize>());
        match dy.try_storage_mut::<f32>() {
            // Our own buffer (the usual case): in place.
            Some(d) if d.len() == n => through_activation(d, y, activation),
            _ => {
                let mut d = f32s(&dy).to_vec();
                through_activation(&mut d, y, activation);
                dy = FlexTensor::from_data(TensorData::new(d, g.output().to_vec()));
            }
        }
    }
    let tensor = |data: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(data, shape));
    // The plan exists: the forward made it, with its backward steps.
    if let Some(id) = id_x {
        let dx = onednn::backward_data(&g, epilogue, f32s(&dy), f32s(&weight)).expect("oneDNN backward-data plan");
        grads.register::<Flex>(id, tensor(dx, g.input.to_vec()));
    }
    if id_weight.is_some() || id_bias.is_some() {
        let (dw, db) = onednn::backward_weights(&g, epilogue, f32s(&dy), f32s(&x)).expect("oneDNN backward-weights plan");
        if let Some(id) = id_weight {
            grads.register::<Flex>(id, tensor(dw, g.weight.to_vec()));
        }
        if let Some(id) = id_bias {
            grads.register::<Flex>(id, tensor(db, vec![g.weight[0]]));
        }
    }
    dy
}

#[cfg(test)]
mod tests {
    use burn::tensor::activation::{sigmoid, tanh};
    use burn::tensor::module::conv2d as burn_conv2d;
    use burn::tensor::ops::ConvOptions;
    use burn::tensor::{Distribution, Tensor};

    use super::*;
    use crate::shifted_conv::TEST_GEOMETRIES;
    use crate::test_util::{onednn_loaded as loaded, relative_l2 as rel};
    use burn::tensor::Device;

    /// (batch, C_in, C_out, h, w, kernel, stride, padding, dilation).
    type Case = (usize, usize, usize, usize, usize, [usize; 2], [usize; 2], [(usize, usize); 2], [usize; 2]);

    /// The model's strided, 1×1, 7×7, single-channel and dilated shapes, one
    /// large enough to run multi-threaded, besides the stride-1 ones of
    /// `TEST_GEOMETRIES`.
    fn cases() -> Vec<Case> {
        let mut cases: Vec<Case> = vec![
            (2, 3, 8, 20, 24, [7, 7], [2, 2], [(3, 3), (3, 3)], [1, 1]),
            (1, 16, 24, 12, 16, [3, 3], [2, 2], [(1, 1), (1, 1)], [1, 1]),
            (3, 8, 12, 9, 11, [1, 1], [2, 2], [(0, 0), (0, 0)], [1, 1]),
            (1, 20, 6, 10, 10, [3, 3], [1, 1], [(2, 2), (2, 2)], [2, 2]),
            (1, 1, 16, 8, 10, [7, 7], [1, 1], [(3, 3), (3, 3)], [1, 1]),
            (1, 64, 1, 6, 8, [3, 3], [1, 1], [(1, 1), (1, 1)], [1, 1]),
            (5, 8, 8, 15, 20, [3, 3], [1, 1], [(1, 1), (1, 1)], [1, 1]),
            // Above `serial_below` (2.3·10⁸ FLOPs): oneDNN on all its threads.
            (1, 64, 64, 48, 64, [3, 3], [1, 1], [(1, 1), (1, 1)], [1, 1]),
        ];
        cases.extend(TEST_GEOMETRIES.iter().map(|&(b, cin, cout, h, w, k, p)| (b, cin, cout, h, w, k, [1, 1], p, [1, 1])));
        cases
    }

    /// Inference: every element within 1e-4 of max(1, |value|) of burn's
    /// convolution (sums of up to 3,456 products in another order).
    #[test]
    fn inference_matches_burn() {
        if !loaded() {
            return;
        }
        let device = Device::flex();
        for (b, cin, cout, h, w, kernel, stride, padding, dilation) in cases() {
            let x = Tensor::<4>::random([b, cin, h, w], Distribution::Normal(0.0, 1.0), &device);
            let weight = Tensor::<4>::random([cout, cin, kernel[0], kernel[1]], Distribution::Normal(0.0, 0.1), &device);
            let bias = Tensor::<1>::random([cout], Distribution::Normal(0.0, 1.0), &device);
            let ours = conv2d(x.clone(), weight.clone(), Some(bias.clone()), stride, padding, dilation, Activation::Identity).expect("a oneDNN kernel");
            let reference = burn_conv2d(x, weight, Some(bias), ConvOptions::new_with_padding(stride, padding, dilation, 1));
            assert_eq!(ours.dims(), reference.dims(), "{kernel:?} stride {stride:?}: output shape");
            let scale = reference.clone().abs().clamp_min(1.0);
            let err = ((ours - reference).abs() / scale).max().into_scalar::<f32>();
            assert!(err < 1e-4, "{cin}→{cout} {kernel:?} stride {stride:?} {padding:?} dilation {dilation:?}: error {err}");
        }
    }

    /// Training: output as above, and the gradients of the input, weight and
    /// bias within 1e-5 relative L2 of burn's (the bias: see below).
    #[test]
    fn training_matches_burn_with_gradients() {
        if !loaded() {
            return;
        }
        let device = Device::flex().autodiff();
        for (b, cin, cout, h, w, kernel, stride, padding, dilation) in cases() {
            let leaf = |shape: [usize; 4], std| Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device).require_grad();
            let x = leaf([b, cin, h, w], 1.0);
            let weight = leaf([cout, cin, kernel[0], kernel[1]], 0.1);
            let bias = Tensor::<1>::random([cout], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let options = ConvOptions::new_with_padding(stride, padding, dilation, 1);
            let reference = burn_conv2d(x.clone(), weight.clone(), Some(bias.clone()), options);
            // A fixed random output gradient: the loss is Σ g·y.
            let g = Tensor::<4>::random(reference.dims(), Distribution::Normal(0.0, 1.0), &device);
            let grads_ref = (reference.clone() * g.clone()).sum().backward();
            let ours = conv2d_training(x.clone(), weight.clone(), bias.clone(), stride, padding, dilation, Activation::Identity).expect("a oneDNN kernel");
            let grads_ours = (ours.clone() * g.clone()).sum().backward();
            let what = format!("{cin}→{cout} {kernel:?} stride {stride:?} {padding:?} dilation {dilation:?}");
            let scale = reference.clone().abs().clamp_min(1.0);
            let err = ((ours - reference).abs() / scale).max().into_scalar::<f32>();
            assert!(err < 1e-4, "{what}: output error {err}");
            let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
            let dx = rel(grad(&x, &grads_ours), grad(&x, &grads_ref));
            let dw = rel(grad(&weight, &grads_ours), grad(&weight, &grads_ref));
            assert!(dx < 1e-5 && dw < 1e-5, "{what}: gradient errors x {dx}, weight {dw}");
            // The bias gradient is Σ g per channel, a sum that cancels: burn's
            // f32 sum is no exact reference for it. Against the f64 sum, the
            // error must stay within 1e-5 of Σ |g| (one term missing or
            // doubled would be ~1e-3 of it).
            let g = g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            let db = bias.grad(&grads_ours).unwrap().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            let plane = g.len() / (b * cout);
            for (c, &db) in db.iter().enumerate() {
                let terms = (0..b).flat_map(|n| g[(n * cout + c) * plane..][..plane].iter().map(|&v| v as f64));
                let (sum, magnitude) = terms.fold((0.0, 0.0), |(s, m), v| (s + v, m + v.abs()));
                assert!((db as f64 - sum).abs() <= 1e-5 * magnitude, "{what}: bias gradient {db} against {sum} (Σ|g| {magnitude})");
            }
        }
    }

    /// Training with the activation in the operation, and with an addend
    /// before it (oneDNN's sum post-op, [`conv2d_plus_then`]): output within
    /// 1e-5 of max(1, |value|) and the input, weight, bias and addend gradients within 1e-5
    /// relative L2 of burn's convolution (plus the addend) followed by
    /// burn's activation, for each activation and a strided, a 1-D and a
    /// large (multi-threaded) geometry.
    #[test]
    fn activated_training_matches_burn_with_gradients() {
        if !loaded() {
            return;
        }
        let device = Device::flex().autodiff();
        let geometries: [Case; 3] = [
            (2, 5, 12, 11, 14, [3, 3], [2, 2], [(1, 1), (1, 1)], [1, 1]),
            (2, 40, 24, 7, 9, [1, 5], [1, 1], [(0, 0), (2, 2)], [1, 1]),
            (1, 64, 64, 48, 64, [3, 3], [1, 1], [(1, 1), (1, 1)], [1, 1]),
        ];
        for (b, cin, cout, h, w, kernel, stride, padding, dilation) in geometries {
            for activation in [Activation::Identity, Activation::Relu, Activation::Sigmoid, Activation::Tanh] {
                for with_addend in [false, true] {
                    let leaf = |shape: [usize; 4], std| Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device).require_grad();
                    let x = leaf([b, cin, h, w], 1.0);
                    let weight = leaf([cout, cin, kernel[0], kernel[1]], 0.1);
                    let bias = Tensor::<1>::random([cout], Distribution::Normal(0.0, 0.5), &device).require_grad();
                    let options = ConvOptions::new_with_padding(stride, padding, dilation, 1);
                    let conv = burn_conv2d(x.clone(), weight.clone(), Some(bias.clone()), options);
                    let addend = leaf(conv.dims(), 1.0);
                    let pre = if with_addend { conv + addend.clone() } else { conv };
                    let ours = if with_addend {
                        conv2d_plus_then_training(x.clone(), weight.clone(), bias.clone(), addend.clone(), stride, padding, dilation, activation)
                    } else {
                        conv2d_training(x.clone(), weight.clone(), bias.clone(), stride, padding, dilation, activation)
                    };
                    let ours = ours.expect("a oneDNN kernel");
                    let reference = match activation {
                        Activation::Identity => pre,
                        // Where the pre-activation lies within rounding of
                        // zero, the two sums may fall on either side of it and
                        // ReLU's derivative flips there (one flip among 2·10⁵
                        // outputs is ~0.5 % of the gradient). The subgradient
                        // at such a tie is a free choice, so the reference
                        // takes our side of it: the mask of our output, with
                        // the output itself still checked within 1e-5.
                        Activation::Relu => pre * ours.clone().detach().greater_elem(0.0).float(),
                        Activation::Sigmoid => sigmoid(pre),
                        Activation::Tanh => tanh(pre),
                    };
                    let g = Tensor::<4>::random(reference.dims(), Distribution::Normal(0.0, 1.0), &device);
                    let grads_ref = (reference.clone() * g.clone()).sum().backward();
                    let grads_ours = (ours.clone() * g).sum().backward();
                    let what = format!("{activation:?} (addend: {with_addend}) {cin}→{cout} {kernel:?} stride {stride:?}");
                    // Relative to max(1, |reference|): a 576-term sum of
                    // magnitude 3 summed in another order (oneDNN's AVX2
                    // kernels on AMD, its AVX-512 ones on Intel) differs by
                    // about 1e-5 at its rarest elements.
                    let err = ((ours - reference.clone()).abs() / reference.abs().clamp_min(1.0)).max().into_scalar::<f32>();
                    assert!(err < 1e-5, "{what}: output error {err}");
                    let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
                    let dx = rel(grad(&x, &grads_ours), grad(&x, &grads_ref));
                    let dw = rel(grad(&weight, &grads_ours), grad(&weight, &grads_ref));
                    let db = rel(bias.grad(&grads_ours).expect("a bias gradient"), bias.grad(&grads_ref).expect("a bias gradient"));
                    assert!(dx < 1e-5 && dw < 1e-5 && db < 1e-5, "{what}: gradient errors x {dx}, weight {dw}, bias {db}");
                    if with_addend {
                        let da = rel(grad(&addend, &grads_ours), grad(&addend, &grads_ref));
                        assert!(da < 1e-5, "{what}: addend gradient error {da}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_frozen_input_gets_no_gradient() {
        if !loaded() {
            return;
        }
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::random([1, 3, 8, 8], Distribution::Normal(0.0, 1.0), &device);
        let weight = Tensor::<4>::random([4, 3, 3, 3], Distribution::Normal(0.0, 0.1), &device).require_grad();
        let bias = Tensor::<1>::zeros([4], &device).require_grad();
        let grads = conv2d_training(x.clone(), weight.clone(), bias, [1, 1], [(1, 1), (1, 1)], [1, 1], Activation::Identity).unwrap().sum().backward();
        assert!(x.grad(&grads).is_none());
        assert!(weight.grad(&grads).expect("a weight gradient").abs().sum().into_scalar::<f32>() > 0.0);
    }
}
