//! BatchNorm with PyTorch's semantics and state-dict names.
//!
//! burn-nn's `BatchNorm` names its affine parameters `gamma`/`beta` and folds
//! the biased batch variance into `running_var`; PyTorch folds the unbiased
//! one. Ours keeps PyTorch's names and update so that checkpoints move both
//! ways and running statistics evolve as in the reference implementation.

use burn::module::{Module, Param, RunningState};
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::ops::{conv_weights, Activation, ConvWeights, InferenceStatistics, Ops};
use crate::precision::like;

#[derive(Module, Debug)]
pub struct BatchNorm2d {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
    pub running_mean: RunningState<Tensor<1>>,
    pub running_var: RunningState<Tensor<1>>,
    pub momentum: f64,
    pub epsilon: f64,
}

impl BatchNorm2d {
    pub fn new(channels: usize, epsilon: f64, momentum: f64, device: &Device) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::ones([channels], device)),
            bias: Param::from_tensor(Tensor::zeros([channels], device)),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
            momentum,
            epsilon,
        }
    }

    /// BN(x), then a ReLU if `then_relu`: batch statistics in training
    /// (and the running statistics updated), the running ones otherwise.
    pub fn forward(&self, x: Tensor<4>, then_relu: bool, ops: &Ops) -> Tensor<4> {
        if !ops.training() {
            let stats = InferenceStatistics {
                gamma: self.weight.val(),
                beta: self.bias.val(),
                mean: self.running_mean.value_sync(),
                var: self.running_var.value_sync(),
                epsilon: self.epsilon,
            };
            return ops.batch_norm_inference(x, stats, || self.inference_affine(), then_relu);
        }
        let y = self.forward_train(x, ops);
        if then_relu {
            relu(y)
        } else {
            y
        }
    }

    /// BN(conv(x)), then a ReLU if `then_relu`. In inference the seam may
    /// run the three as one kernel, this BatchNorm folded into the
    /// convolution ([`Ops::conv_affine`]).
    pub fn after_conv(&self, conv: &Conv2d, x: Tensor<4>, then_relu: bool, ops: &Ops) -> Tensor<4> {
        let activation = if then_relu { Activation::Relu } else { Activation::Identity };
        ops.conv_affine(x, || self.folded_into(conv), activation, |x| self.forward(ops.conv(conv, x, Activation::Identity), then_relu, ops))
    }

    /// `conv`'s weights with this BatchNorm's inference map folded in, in
    /// the kernels' terms.
    pub fn folded_into(&self, conv: &Conv2d) -> ConvWeights {
        conv_weights(conv, Some(self.inference_affine()))
    }

    /// Inference as an affine map per channel, y = a·x + d, with
    /// a = γ/√(var + ε) and d = β − a·mean from the running statistics.
    pub fn inference_affine(&self) -> (Vec<f32>, Vec<f32>) {
        let values = |t: Tensor<1>| t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 statistics");
        let (gamma, beta) = (values(self.weight.val()), values(self.bias.val()));
        let (mean, var) = (values(self.running_mean.value_sync()), values(self.running_var.value_sync()));
        let a: Vec<f32> = (0..gamma.len()).map(|k| (gamma[k] as f64 / (var[k] as f64 + self.epsilon).sqrt()) as f32).collect();
        let d: Vec<f32> = (0..gamma.len()).map(|k| beta[k] - a[k] * mean[k]).collect();
        (a, d)
    }

    /// The running mean and variance, with any pending update folded in.
    pub fn statistics(&self) -> (Tensor<1>, Tensor<1>) {
        (self.running_mean.value_sync(), self.running_var.value_sync())
    }

    /// Sets the running statistics back to `(mean, var)` (from
    /// [`Self::statistics`]), discarding what forwards since then folded in:
    /// a training step that is skipped must not leave its statistics behind.
    pub fn restore_statistics(&self, (mean, var): (Tensor<1>, Tensor<1>)) {
        // `update` folds the pending value in and queues this one, which
        // `value_sync` then folds: the pending value is replaced.
        self.running_mean.update(mean);
        self.running_mean.value_sync();
        self.running_var.update(var);
        self.running_var.value_sync();
    }

    fn forward_train(&self, x: Tensor<4>, ops: &Ops) -> Tensor<4> {
        let device = x.device();
        let (output, stats) = ops.batch_norm_train(x, self.weight.val(), self.bias.val(), self.epsilon);
        if ops.keeps_running_statistics() {
            let m = self.momentum;
            let mean = self.running_mean.value_sync().to_device(&device);
            let var = self.running_var.value_sync().to_device(&device);
            let (batch_mean, batch_var) = (like(stats.mean.detach(), &mean), like(stats.unbiased, &var));
            self.running_mean.update(mean.mul_scalar(1.0 - m).add(batch_mean.mul_scalar(m)).detach());
            self.running_var.update(var.mul_scalar(1.0 - m).add(batch_var.mul_scalar(m)).detach());
        }
        output
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, Distribution};

    use super::*;

    /// A forward on a non-finite batch poisons the running statistics;
    /// restoring takes them back exactly, pending update included.
    #[test]
    fn restoring_takes_back_a_forwards_statistics() {
        let device = Device::flex().autodiff();
        let ops = Ops::choose(&device, DType::F32);
        let bn = BatchNorm2d::new(3, 1e-5, 0.1, &device);
        let x = || Tensor::<4>::random([2, 3, 4, 5], Distribution::Normal(1.0, 2.0), &device);
        let _ = bn.forward(x(), false, &ops);
        let before = bn.statistics();
        let host = |t: Tensor<1>| t.try_to_vec_as::<f32>().unwrap();
        let (mean, var) = (host(before.0.clone()), host(before.1.clone()));
        let _ = bn.forward(x().mul_scalar(f32::NAN), false, &ops);
        assert!(host(bn.statistics().0).iter().any(|v| v.is_nan()), "the NaN batch reached the statistics");
        let _ = bn.forward(x().mul_scalar(f32::NAN), false, &ops);
        bn.restore_statistics(before);
        assert_eq!((host(bn.running_mean.value()), host(bn.running_var.value())), (mean.clone(), var.clone()));
        // And the next forward folds in from there.
        let _ = bn.forward(x(), false, &ops);
        assert!(host(bn.statistics().0).iter().all(|v| v.is_finite()));
    }
}
