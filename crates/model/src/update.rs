//! The recurrent update (docs/model.md, iteration step 5): motion encoder, separable
//! ConvGRU and the depth head.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::layers::{constant_bias, conv, conv_k};
use crate::ops::{conv_weights, Activation, ConvWeights, Ops, Split, StepWeights};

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

    /// The context's share of the z‖r and q convolutions (their input is
    /// `h ‖ context ‖ m ‖ D`), once per forward.
    fn context_share(&self, context: Tensor<4>, hidden: usize, ops: &Ops) -> GruContext {
        let part = hidden..hidden + context.dims()[1];
        GruContext { zr: ops.split(&[&self.convz, &self.convr], part.clone(), context.clone()), q: ops.split(&[&self.convq], part, context) }
    }

    /// h ← (1 − z)·h + z·q with z, r = σ(conv([h ‖ x])), q = tanh(conv([r·h ‖ x]));
    /// `rest` is `m ‖ D`, x without the context.
    fn forward(&self, h: Tensor<4>, rest: Tensor<4>, share: &GruContext, ops: &Ops) -> Tensor<4> {
        // convz and convr read the same input: one convolution computes both.
        let zr = ops.conv_split(&share.zr, Tensor::cat(vec![h.clone(), rest.clone()], 1), Activation::Sigmoid);
        let q = ops.conv_split(&share.q, ops.gru_reset_concat(zr.clone(), h.clone(), rest), Activation::Tanh);
        ops.gru_blend(zr, h, q)
    }

    /// z‖r stacked, then q, in the kernels' terms.
    fn kernel_weights(&self) -> [ConvWeights; 2] {
        [ConvWeights::stacked(vec![conv_weights(&self.convz, None), conv_weights(&self.convr, None)]), conv_weights(&self.convq, None)]
    }
}

/// The context's share of one GRU's z‖r and q convolutions.
#[derive(Clone, Debug)]
struct GruContext {
    zr: Split,
    q: Split,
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

    /// The context's share of both GRUs' convolutions: the context is the
    /// same in every iteration, a third of the GRUs' input.
    pub fn context_share(&self, context: Tensor<4>, ops: &Ops) -> UpdateContext {
        let hidden = self.head0.weight.dims()[1];
        UpdateContext { gru_h: self.gru_h.context_share(context.clone(), hidden, ops), gru_v: self.gru_v.context_share(context, hidden, ops) }
    }

    /// The new hidden state and ΔD from the lookup `corr` and the depth.
    /// The iteration step's layers in the channels-last kernels' terms, with
    /// the offset head's (`offsets`) and the lookup's `radius`.
    pub fn step_weights(&self, offsets: Option<[ConvWeights; 2]>, radius: usize) -> StepWeights {
        let plain = |c: &Conv2d| conv_weights(c, None);
        StepWeights {
            offsets,
            corr: [plain(&self.corr0), plain(&self.corr1)],
            depth: [plain(&self.depth0), plain(&self.depth1)],
            motion: plain(&self.motion),
            gru: [self.gru_h.kernel_weights(), self.gru_v.kernel_weights()],
            head: [plain(&self.head0), plain(&self.head1)],
            radius,
        }
    }

    pub fn forward(&self, hidden: Tensor<4>, context: &UpdateContext, corr: Tensor<4>, depth: Tensor<4>, ops: &Ops) -> (Tensor<4>, Tensor<4>) {
        let rest = Tensor::cat(vec![self.motion(corr, depth.clone(), ops), depth], 1);
        let h = self.gru_h.forward(hidden, rest.clone(), &context.gru_h, ops);
        let h = self.gru_v.forward(h, rest, &context.gru_v, ops);
        let delta = ops.conv(&self.head1, ops.conv(&self.head0, h.clone(), Activation::Relu), Activation::Identity);
        (h, delta)
    }

    /// The motion features m from the correlation and the depth.
    fn motion(&self, corr: Tensor<4>, depth: Tensor<4>, ops: &Ops) -> Tensor<4> {
        let relu = Activation::Relu;
        let c = ops.conv(&self.corr1, ops.conv(&self.corr0, corr, relu), relu);
        let d = ops.conv(&self.depth1, ops.conv(&self.depth0, depth, relu), relu);
        ops.conv(&self.motion, Tensor::cat(vec![c, d], 1), relu)
    }
}
