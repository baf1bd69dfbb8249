//! BatchNorm with PyTorch's semantics and state-dict names.
//!
//! burn-nn's `BatchNorm` names its affine parameters `gamma`/`beta` and folds
//! the biased batch variance into `running_var`; PyTorch folds the unbiased
//! one. Ours keeps PyTorch's names and update so that checkpoints move both
//! ways and running statistics evolve as in the reference implementation.

use burn::module::{Module, Param, RunningState};
use burn::tensor::module::{batch_norm, batch_norm_train};
use burn::tensor::activation::relu;
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::batch_norm_grad;
use crate::shifted_conv::{f32s, read_flex};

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
        self.forward_maybe_relu(x, false)
    }

    /// ReLU(BN(x)): in inference on flex one pass, instead of burn's
    /// normalisation (a pass per operation) and a ReLU pass.
    pub fn forward_relu(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_maybe_relu(x, true)
    }

    fn forward_maybe_relu(&self, x: Tensor<4>, then_relu: bool) -> Tensor<4> {
        if x.device().is_autodiff() {
            let y = self.forward_train(x);
            return if then_relu { relu(y) } else { y };
        }
        if x.device() == Device::flex() && x.dtype() == DType::F32 {
            return self.inference_flex(x, then_relu);
        }
        let device = x.device();
        let y = batch_norm(
            x,
            self.weight.val(),
            self.bias.val(),
            self.running_mean.value_sync().to_device(&device),
            self.running_var.value_sync().to_device(&device),
            self.epsilon,
        );
        if then_relu { relu(y) } else { y }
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

    /// [`Self::inference_affine`] in one pass, with the ReLU in it.
    fn inference_flex(&self, x: Tensor<4>, then_relu: bool) -> Tensor<4> {
        let device = x.device();
        let [b, c, h, w] = x.dims();
        let (a, d) = self.inference_affine();
        let x = read_flex(x);
        let mut y = vec![0f32; b * c * h * w];
        y.par_chunks_exact_mut(h * w).zip(f32s(&x).par_chunks_exact(h * w)).enumerate().for_each(|(k, (y, x))| {
            let (a, d) = (a[k % c], d[k % c]);
            if then_relu {
                y.iter_mut().zip(x).for_each(|(y, &x)| *y = (a * x + d).max(0.0));
            } else {
                y.iter_mut().zip(x).for_each(|(y, &x)| *y = a * x + d);
            }
        });
        Tensor::from_data(TensorData::new(y, [b, c, h, w]), &device)
    }

    fn forward_train(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, _, h, w] = x.dims();
        let n = (b * h * w) as f64;
        let device = x.device();
        // On flex, our own operation: burn's is a chain of whole-map passes.
        let (output, batch_mean, batch_var) = if batch_norm_grad::applies(&x) {
            batch_norm_grad::batch_norm_train(x, self.weight.val(), self.bias.val(), self.epsilon)
        } else {
            let out = batch_norm_train(x, self.weight.val(), self.bias.val(), self.epsilon);
            (out.output, out.mean, out.variance)
        };
        let m = self.momentum;
        let unbiased = batch_var.detach().mul_scalar(n / (n - 1.0).max(1.0));
        let mean = self.running_mean.value_sync().to_device(&device);
        let var = self.running_var.value_sync().to_device(&device);
        self.running_mean
            .update(mean.mul_scalar(1.0 - m).add(batch_mean.detach().mul_scalar(m)).detach());
        self.running_var
            .update(var.mul_scalar(1.0 - m).add(unbiased.mul_scalar(m)).detach());
        output
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// The one-pass inference normalisation (and its ReLU) against burn's
    /// `batch_norm` with the same running statistics: within 1e-5 of
    /// max(1, |value|) per element.
    #[test]
    fn flex_inference_matches_burn() {
        let device = Device::flex();
        let c = 6;
        let mut bn = BatchNorm2d::new(c, 1e-5, 0.1, &device);
        crate::test_util::randomise_batch_norm(&mut bn);
        let x = Tensor::<4>::random([3, c, 5, 7], Distribution::Normal(2.0, 2.0), &device);
        let reference = batch_norm(
            x.clone(),
            bn.weight.val(),
            bn.bias.val(),
            bn.running_mean.value_sync(),
            bn.running_var.value_sync(),
            bn.epsilon,
        );
        let err = |a: Tensor<4>, r: Tensor<4>| ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>();
        assert!(err(bn.forward(x.clone()), reference.clone()) < 1e-5);
        assert!(err(bn.forward_relu(x), relu(reference)) < 1e-5);
    }
}
