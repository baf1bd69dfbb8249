//! The recurrent update (SPEC, iteration step 5): motion encoder, separable
//! ConvGRU and the depth head.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::layers::{constant_bias, conv, conv_forward, conv_k, fused_conv_forward};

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
        let hidden = h.dims()[1];
        let hx = Tensor::cat(vec![h.clone(), x.clone()], 1);
        // convz and convr read the same input: one convolution computes both.
        let zr = sigmoid(fused_conv_forward(&[&self.convz, &self.convr], hx));
        let z = zr.clone().slice_dim(1, 0..hidden);
        let r = zr.slice_dim(1, hidden..2 * hidden);
        let q = tanh(conv_forward(&self.convq, Tensor::cat(vec![r * h.clone(), x], 1)));
        // h = (1 − z)·h + z·q
        h.clone() + z * (q - h)
    }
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
        let c = relu(conv_forward(&self.corr1, relu(conv_forward(&self.corr0, corr))));
        let d = relu(conv_forward(&self.depth1, relu(conv_forward(&self.depth0, depth.clone()))));
        let m = relu(conv_forward(&self.motion, Tensor::cat(vec![c, d], 1)));
        let x = Tensor::cat(vec![context, m, depth], 1);
        let h = self.gru_v.forward(self.gru_h.forward(hidden, x.clone()), x);
        let delta = conv_forward(&self.head1, relu(conv_forward(&self.head0, h.clone())));
        (h, delta)
    }
}
