//! The recurrent update (SPEC, iteration step 5): motion encoder, separable
//! ConvGRU and the depth head.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::config::RamDepthConfig;
use crate::gru_grad;
use crate::layers::{constant_bias, conv, conv_forward, conv_k, conv_relu_forward, explicit_padding, fused_conv_then, InvariantSplit};
use crate::onednn_conv::{conv_parts_any, Activation, ELEMENTWISE_CHUNK};
use crate::shifted_conv::{self, f32s, read_flex, Part};

/// One ConvGRU with a 1-D kernel (1×5 or 5×1).
#[derive(Module, Debug)]
pub struct ConvGru {
    pub convz: Conv2d,
    pub convr: Conv2d,
    pub convq: Conv2d,
}

impl ConvGru {
    fn new(hidden: usize, input: usize, kernel: [usize; 2], device: &Device) -> Self {
        let c = || conv(hidden + input, hidden, kernel, 1, device);
        Self { convz: c(), convr: c(), convq: c() }
    }

    pub fn forward(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        let w = self.convq.weight.val();
        if shifted_conv::applies(&x, &w, self.convq.stride, self.convq.dilation, self.convq.groups)
            && shifted_conv::applies(&h, &w, self.convq.stride, self.convq.dilation, self.convq.groups)
        {
            return self.forward_fused(h, x);
        }
        self.forward_generic(h, x)
    }

    /// The context's share of this GRU's convolutions, for
    /// [`Self::forward_split`]: its input is `h ‖ context ‖ m ‖ D` (SPEC).
    fn context_share(&self, context: Tensor<4>, hidden: usize) -> GruContext {
        let part = hidden..hidden + context.dims()[1];
        GruContext {
            zr: InvariantSplit::new(&[&self.convz, &self.convr], part.clone(), context.clone()),
            q: InvariantSplit::new(&[&self.convq], part, context),
        }
    }

    /// The step with the context split out of its convolutions: `rest` is
    /// `m ‖ D`, the GRU input without the context.
    fn forward_split(&self, h: Tensor<4>, rest: Tensor<4>, share: &GruContext) -> Tensor<4> {
        let zr = share.zr.forward(Tensor::cat(vec![h.clone(), rest.clone()], 1), Activation::Sigmoid);
        if gru_grad::applies(&[&zr, &h, &rest]) {
            let q = share.q.forward(gru_grad::reset_concat(zr.clone(), h.clone(), rest), Activation::Tanh);
            return gru_grad::blend(zr, h, q);
        }
        let hidden = h.dims()[1];
        let z = zr.clone().slice_dim(1, 0..hidden);
        let r = zr.slice_dim(1, hidden..2 * hidden);
        let q = share.q.forward(Tensor::cat(vec![r * h.clone(), rest], 1), Activation::Tanh);
        h.clone() + z * (q - h)
    }

    fn forward_generic(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        let hidden = h.dims()[1];
        let hx = Tensor::cat(vec![h.clone(), x.clone()], 1);
        // convz and convr read the same input: one convolution computes both.
        let zr = fused_conv_then(&[&self.convz, &self.convr], hx, Activation::Sigmoid);
        if gru_grad::applies(&[&zr, &h, &x]) {
            let q = fused_conv_then(&[&self.convq], gru_grad::reset_concat(zr.clone(), h.clone(), x), Activation::Tanh);
            return gru_grad::blend(zr, h, q);
        }
        let z = zr.clone().slice_dim(1, 0..hidden);
        let r = zr.slice_dim(1, hidden..2 * hidden);
        let q = fused_conv_then(&[&self.convq], Tensor::cat(vec![r * h.clone(), x], 1), Activation::Tanh);
        // h = (1 − z)·h + z·q
        h.clone() + z * (q - h)
    }

    /// The same step for inference on flex, without its concatenations
    /// (the convolutions read h, x and r·h where they lie; oneDNN, where
    /// installed, on one copy of them, applying σ and tanh in its kernel)
    /// and with each remaining element-wise step in one parallel pass:
    /// about a third of the step was those copies and passes
    /// (BENCHMARKS.md, "Sixth session" and "Ninth session").
    fn forward_fused(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        let device = h.device();
        let [b, hidden, height, width] = h.dims();
        let inputs = x.dims()[1];
        let plane = height * width;
        let [_, cin, kh, kw] = self.convq.weight.dims();
        let padding = explicit_padding(&self.convq);
        let zr_weight = read_flex(Tensor::cat(vec![self.convz.weight.val(), self.convr.weight.val()], 0));
        let bias = |c: &Conv2d| c.bias.as_ref().expect("biased GRU convolutions").val();
        let zr_bias = read_flex(Tensor::cat(vec![bias(&self.convz), bias(&self.convr)], 0));
        let (q_weight, q_bias) = (read_flex(self.convq.weight.val()), read_flex(bias(&self.convq)));
        let (h, x) = (read_flex(h), read_flex(x));
        let (h, x) = (f32s(&h), f32s(&x));
        let x_part = || Part::whole(x, inputs, plane);

        // [z, r] = σ(convz, convr) per image.
        let (mut zr, _) = conv_parts_any(
            &[Part::whole(h, hidden, plane), x_part()],
            [b, height, width],
            f32s(&zr_weight),
            &[2 * hidden, cin, kh, kw],
            Some(f32s(&zr_bias)),
            padding,
            Activation::Sigmoid,
        );
        // r ← r·h in place.
        let map = hidden * plane;
        zr.par_chunks_exact_mut(map).skip(1).step_by(2).zip(h.par_chunks_exact(map)).for_each(|(r, h)| {
            r.par_chunks_mut(ELEMENTWISE_CHUNK).zip(h.par_chunks(ELEMENTWISE_CHUNK)).for_each(|(r, h)| {
                r.iter_mut().zip(h).for_each(|(r, h)| *r *= h);
            });
        });
        let rh = Part { data: &zr[map..], channels: hidden, image_stride: 2 * map };
        let (mut q, shape) = conv_parts_any(
            &[rh, x_part()],
            [b, height, width],
            f32s(&q_weight),
            &[hidden, cin, kh, kw],
            Some(f32s(&q_bias)),
            padding,
            Activation::Tanh,
        );
        // h + z·(q − h), per image.
        q.par_chunks_exact_mut(map).zip(zr.par_chunks_exact(2 * map)).zip(h.par_chunks_exact(map)).for_each(|((q, zr), h)| {
            q.par_chunks_mut(ELEMENTWISE_CHUNK).zip(zr[..map].par_chunks(ELEMENTWISE_CHUNK)).zip(h.par_chunks(ELEMENTWISE_CHUNK)).for_each(
                |((q, z), h)| {
                    for ((q, z), h) in q.iter_mut().zip(z).zip(h) {
                        *q = h + z * (*q - h);
                    }
                },
            );
        });
        Tensor::from_data(TensorData::new(q, shape), &device)
    }
}

/// The context's share of one GRU's z‖r and q convolutions.
#[derive(Clone, Debug)]
struct GruContext {
    zr: InvariantSplit,
    q: InvariantSplit,
}

/// The context's share of the update's convolutions (both GRUs), computed
/// once per forward ([`UpdateBlock::context_share`]).
#[derive(Clone, Debug)]
pub struct UpdateContext {
    gru_h: GruContext,
    gru_v: GruContext,
}

#[derive(Module, Debug)]
pub struct UpdateBlock {
    pub corr0: Conv2d,
    pub corr1: Conv2d,
    pub depth0: Conv2d,
    pub depth1: Conv2d,
    pub motion: Conv2d,
    pub gru_h: ConvGru,
    pub gru_v: ConvGru,
    pub head0: Conv2d,
    pub head1: Conv2d,
}

impl UpdateBlock {
    pub fn new(cfg: &RamDepthConfig, device: &Device) -> Self {
        let [c0, c1] = cfg.corr_dims;
        let [d0, d1] = cfg.depth_dims;
        let gru_input = cfg.context_dim + cfg.motion_dim;
        Self {
            corr0: conv_k(cfg.samples(), c0, 1, 1, device),
            corr1: conv_k(c0, c1, 3, 1, device),
            depth0: conv_k(1, d0, 7, 1, device),
            depth1: conv_k(d0, d1, 3, 1, device),
            motion: conv_k(c1 + d1, cfg.motion_dim - 1, 3, 1, device),
            gru_h: ConvGru::new(cfg.hidden_dim, gru_input, [1, 5], device),
            gru_v: ConvGru::new(cfg.hidden_dim, gru_input, [5, 1], device),
            head0: conv_k(cfg.hidden_dim, cfg.head_dim, 3, 1, device),
            head1: constant_bias(conv_k(cfg.head_dim, 1, 3, 1, device), cfg.initial_step),
        }
    }

    /// Returns the new hidden state and ΔD.
    pub fn forward(
        &self,
        hidden: Tensor<4>,
        context: Tensor<4>,
        corr: Tensor<4>,
        depth: Tensor<4>,
    ) -> (Tensor<4>, Tensor<4>) {
        let x = Tensor::cat(vec![context, self.motion(corr, depth.clone()), depth], 1);
        let h = self.gru_v.forward(self.gru_h.forward(hidden, x.clone()), x);
        let delta = self.depth_step(h.clone());
        (h, delta)
    }

    /// The context's share of both GRUs' convolutions, for
    /// [`Self::forward_split`]: in training, where each iteration's
    /// convolutions keep their inputs for the backward, a third of the GRUs'
    /// work and memory is the context, the same in every iteration.
    pub fn context_share(&self, context: Tensor<4>) -> UpdateContext {
        let hidden = self.head0.weight.dims()[1];
        UpdateContext { gru_h: self.gru_h.context_share(context.clone(), hidden), gru_v: self.gru_v.context_share(context, hidden) }
    }

    /// [`Self::forward`] with the context's share given.
    pub fn forward_split(&self, hidden: Tensor<4>, context: &UpdateContext, corr: Tensor<4>, depth: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let rest = Tensor::cat(vec![self.motion(corr, depth.clone()), depth], 1);
        let h = self.gru_v.forward_split(self.gru_h.forward_split(hidden, rest.clone(), &context.gru_h), rest, &context.gru_v);
        let delta = self.depth_step(h.clone());
        (h, delta)
    }

    /// The motion features m from the correlation and the depth.
    fn motion(&self, corr: Tensor<4>, depth: Tensor<4>) -> Tensor<4> {
        let c = conv_relu_forward(&self.corr1, conv_relu_forward(&self.corr0, corr));
        let d = conv_relu_forward(&self.depth1, conv_relu_forward(&self.depth0, depth));
        conv_relu_forward(&self.motion, Tensor::cat(vec![c, d], 1))
    }

    /// ΔD from the new hidden state.
    fn depth_step(&self, h: Tensor<4>) -> Tensor<4> {
        conv_forward(&self.head1, conv_relu_forward(&self.head0, h))
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::activation::tanh;
    use burn::tensor::Distribution;

    use super::*;

    /// The fused inference step against the generic one, both on flex, for
    /// both kernel shapes and a batch of two: within 1e-5 (|h| < 1).
    #[test]
    fn fused_gru_step_matches_the_generic_one() {
        let device = Device::flex();
        for kernel in [[1, 5], [5, 1]] {
            let gru = ConvGru::new(24, 40, kernel, &device);
            let h = tanh(Tensor::<4>::random([2, 24, 7, 9], Distribution::Normal(0.0, 1.0), &device));
            let x = Tensor::<4>::random([2, 40, 7, 9], Distribution::Normal(0.0, 1.0), &device);
            let fused = gru.forward(h.clone(), x.clone());
            let generic = gru.forward_generic(h, x);
            assert_eq!(fused.dims(), [2, 24, 7, 9]);
            let err = (fused - generic).abs().max().into_scalar::<f32>();
            assert!(err < 1e-5, "{kernel:?}: fused and generic GRU steps differ by {err}");
        }
    }

    /// Training on flex (oneDNN's activated convolutions and the gates as
    /// `gru_grad` operations, where loaded) against the step composed of
    /// burn's convolutions and operations on the same autodiff device: the
    /// new state within 1e-5, the gradients of h, x and every weight
    /// within 1e-5 relative L2, for both kernel shapes and a batch of two.
    #[test]
    fn training_gru_step_matches_burns_composition() {
        use burn::tensor::activation::sigmoid;
        use burn::tensor::module::conv2d;
        use burn::tensor::ops::ConvOptions;
        let device = Device::flex().autodiff();
        for kernel in [[1, 5], [5, 1]] {
            let gru = ConvGru::new(24, 40, kernel, &device);
            let random = |c| Tensor::<4>::random([2, c, 7, 9], Distribution::Normal(0.0, 1.0), &device);
            let (h, x, g) = (tanh(random(24)).detach().require_grad(), random(40).require_grad(), random(24));
            let ours = gru.forward_generic(h.clone(), x.clone());
            let grads = (ours.clone() * g.clone()).sum().backward();
            let padding = [(kernel[0] / 2, kernel[0] / 2), (kernel[1] / 2, kernel[1] / 2)];
            let conv = |c: &Conv2d, input: Tensor<4>| {
                let options = ConvOptions::new_with_padding([1, 1], padding, [1, 1], 1);
                conv2d(input, c.weight.val(), c.bias.as_ref().map(|b| b.val()), options)
            };
            let hx = Tensor::cat(vec![h.clone(), x.clone()], 1);
            let (z, r) = (sigmoid(conv(&gru.convz, hx.clone())), sigmoid(conv(&gru.convr, hx)));
            let q = tanh(conv(&gru.convq, Tensor::cat(vec![r * h.clone(), x.clone()], 1)));
            let reference = (z.clone().neg() + 1.0) * h.clone() + z * q;
            let grads_ref = (reference.clone() * g).sum().backward();
            let err = (ours - reference).abs().max().into_scalar::<f32>();
            assert!(err < 1e-5, "{kernel:?}: new state error {err}");
            let rel = crate::test_util::relative_l2::<4>;
            let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
            let (eh, ex) = (rel(grad(&h, &grads), grad(&h, &grads_ref)), rel(grad(&x, &grads), grad(&x, &grads_ref)));
            assert!(eh < 1e-5 && ex < 1e-5, "{kernel:?}: gradient errors h {eh}, x {ex}");
            for (name, c) in [("convz", &gru.convz), ("convr", &gru.convr), ("convq", &gru.convq)] {
                let w = c.weight.val();
                let e = rel(grad(&w, &grads), grad(&w, &grads_ref));
                assert!(e < 1e-5, "{kernel:?}: {name} weight gradient error {e}");
            }
        }
    }
}
