//! Gradient clipping by the global L2 norm over all parameters (SPEC: 1.0).
//!
//! burn's `GradientClippingConfig::Norm` clips each tensor by its own norm,
//! which changes the direction of the update; the paper (like PyTorch's
//! `clip_grad_norm_`) scales every gradient by one common factor.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{FloatDType, Tensor};

use crate::reads;

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g.cast(FloatDType::F32).square().sum();
            self.sum = Some(match self.sum.take() {
                Some(sum) => sum + s,
                None => s,
            });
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

/// The squared global L2 norm of all gradients of `model`'s parameters,
/// `[1]`, summed where the gradients are: nothing is read back, so on a
/// GPU the sum joins the queue instead of draining it once per tensor.
/// `None` where no parameter has a gradient.
pub fn squared_norm<M: Module>(model: &M, grads: &GradientsParams) -> Option<Tensor<1>> {
    let mut v = SquaredNorm { grads, sum: None };
    model.visit(&mut v);
    v.sum
}

/// The global L2 norm of all gradients of `model`'s parameters (one read).
pub fn global_norm<M: Module>(model: &M, grads: &GradientsParams) -> f64 {
    squared_norm(model, grads).map_or(0.0, |s| (reads::values(s)[0] as f64).sqrt())
}

/// Scales all gradients so that their global norm, `norm`, is at most
/// `max_norm` (factor max_norm / (norm + 1e-6), as PyTorch); a non-finite
/// norm leaves them untouched. Reads nothing.
pub fn clip_to(model: &impl Module, grads: &mut GradientsParams, norm: f64, max_norm: f64) {
    if norm.is_finite() && norm > max_norm {
        let factor = (max_norm / (norm + 1e-6)) as f32;
        let mut v = Scale { grads, factor, ids: Vec::new() };
        model.visit(&mut v);
    }
}

/// Scales all gradients so that their global norm is at most `max_norm`
/// ([`clip_to`]). Returns the norm before clipping (one read).
pub fn clip_global_norm<M: Module>(model: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let norm = global_norm(model, grads);
    clip_to(model, grads, norm, max_norm);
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
        // The norm is summed on the device and read once.
        let before = crate::reads::count();
        let _ = clip_global_norm(&model, &mut grads, 0.5);
        assert_eq!(crate::reads::count() - before, 1, "one read for all the tensors' norms");
    }
}
