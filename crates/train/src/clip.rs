//! Gradient clipping by the global L2 norm over all parameters (SPEC: 1.0).
//!
//! burn's `GradientClippingConfig::Norm` clips each tensor by its own norm,
//! which changes the direction of the update; the paper (like PyTorch's
//! `clip_grad_norm_`) scales every gradient by one common factor.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: f64,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s: f32 = g.square().sum().into_scalar();
            self.sum += s as f64;
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
    ids: Vec<ParamId>,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if self.ids.contains(&param.id) {
            return;
        }
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
            self.ids.push(param.id);
        }
    }
}

/// The global L2 norm of all gradients of `model`'s parameters.
pub fn global_norm<M: Module>(model: &M, grads: &GradientsParams) -> f64 {
    let mut v = SquaredNorm { grads, sum: 0.0 };
    model.visit(&mut v);
    v.sum.sqrt()
}

/// Scales all gradients so that their global norm is at most `max_norm`
/// (factor max_norm / (norm + 1e-6), as PyTorch). Returns the norm before
/// clipping; a non-finite norm leaves the gradients untouched.
pub fn clip_global_norm<M: Module>(model: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let norm = global_norm(model, grads);
    if norm.is_finite() && norm > max_norm {
        let factor = (max_norm / (norm + 1e-6)) as f32;
        let mut v = Scale { grads, factor, ids: Vec::new() };
        model.visit(&mut v);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[derive(Module, Debug)]
    struct TwoParams {
        a: Param<Tensor<1>>,
        b: Param<Tensor<2>>,
    }

    #[test]
    fn global_clipping_matches_a_hand_computation() {
        let device = Device::flex().autodiff();
        let model = TwoParams { a: Param::from_tensor(Tensor::zeros([2], &device)), b: Param::from_tensor(Tensor::zeros([1, 2], &device)) };
        // loss = 3·a₀ + 4·b₀₁: gradients (3, 0) and ((0, 4)), global norm 5.
        let ca = Tensor::<1>::from_data(TensorData::new(vec![3.0f32, 0.0], [2]), &device);
        let cb = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 4.0], [1, 2]), &device);
        let loss = (model.a.val() * ca).sum() + (model.b.val() * cb).sum();
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let before = clip_global_norm(&model, &mut grads, 1.0);
        assert!((before - 5.0).abs() < 1e-6, "pre-clip norm {before}");
        // Every tensor is scaled by the same factor 1 / (5 + 1e-6); per-tensor
        // clipping would instead have left (3, 0) → (1, 0) and (0, 4) → (0, 1).
        let a: Vec<f32> = grads.get::<1>(model.a.id).unwrap().try_to_vec_as().unwrap();
        let b: Vec<f32> = grads.get::<2>(model.b.id).unwrap().try_to_vec_as().unwrap();
        let factor = 1.0 / (5.0 + 1e-6);
        assert!((a[0] as f64 - 3.0 * factor).abs() < 1e-6 && a[1] == 0.0, "{a:?}");
        assert!(b[0] == 0.0 && (b[1] as f64 - 4.0 * factor).abs() < 1e-6, "{b:?}");
        let after = global_norm(&model, &grads);
        assert!((after - 1.0).abs() < 1e-5, "post-clip norm {after}");
        // Below the threshold nothing changes.
        assert!((clip_global_norm(&model, &mut grads, 10.0) - after).abs() < 1e-9);
    }
}
