//! BatchNorm with PyTorch's semantics and state-dict names.
//!
//! burn-nn's `BatchNorm` names its affine parameters `gamma`/`beta` and folds
//! the biased batch variance into `running_var`; PyTorch folds the unbiased
//! one. Ours keeps PyTorch's names and update so that checkpoints move both
//! ways and running statistics evolve as in the reference implementation.

use burn::module::{Module, Param, RunningState};
use burn::tensor::module::{batch_norm, batch_norm_train};
use burn::tensor::{Device, Tensor};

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

    /// Batch statistics on an autodiff device (training), running statistics
    /// otherwise (inference), as burn's own layers decide.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if x.device().is_autodiff() {
            self.forward_train(x)
        } else {
            let device = x.device();
            batch_norm(
                x,
                self.weight.val(),
                self.bias.val(),
                self.running_mean.value_sync().to_device(&device),
                self.running_var.value_sync().to_device(&device),
                self.epsilon,
            )
        }
    }

    fn forward_train(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, _, h, w] = x.dims();
        let n = (b * h * w) as f64;
        let device = x.device();
        let out = batch_norm_train(x, self.weight.val(), self.bias.val(), self.epsilon);
        let m = self.momentum;
        let unbiased = out.variance.detach().mul_scalar(n / (n - 1.0).max(1.0));
        let mean = self.running_mean.value_sync().to_device(&device);
        let var = self.running_var.value_sync().to_device(&device);
        self.running_mean
            .update(mean.mul_scalar(1.0 - m).add(out.mean.detach().mul_scalar(m)).detach());
        self.running_var
            .update(var.mul_scalar(1.0 - m).add(unbiased.mul_scalar(m)).detach());
        out.output
    }
}
