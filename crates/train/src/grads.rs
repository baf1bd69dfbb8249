//! Gradients by parameter name.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Gradients, Tensor};

/// Visits parameters with their dotted interchange path.
struct Named<'a> {
    grads: Grads<'a>,
    path: Vec<String>,
    out: BTreeMap<String, (Vec<f32>, Vec<usize>)>,
}

/// A backward's gradients, or those of a training step (by parameter id).
enum Grads<'a> {
    Backward(&'a Gradients),
    Params(&'a GradientsParams),
}

impl ModuleVisitor for Named<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = match self.grads {
            Grads::Backward(grads) => param.val().grad(grads),
            Grads::Params(grads) => grads.get::<D>(param.id),
        };
        if let Some(g) = g {
            let data = g.try_to_vec_as::<f32>().expect("f32 gradient");
            self.out.insert(self.path.join("."), (data, g.dims().to_vec()));
        }
    }
}

/// Host copies of every parameter gradient, keyed by interchange name.
pub fn named_gradients<M: Module>(model: &M, grads: &Gradients) -> BTreeMap<String, (Vec<f32>, Vec<usize>)> {
    named(model, Grads::Backward(grads))
}

/// As [`named_gradients`], for the gradients of a training step.
pub fn named_step_gradients<M: Module>(model: &M, grads: &GradientsParams) -> BTreeMap<String, (Vec<f32>, Vec<usize>)> {
    named(model, Grads::Params(grads))
}

fn named<M: Module>(model: &M, grads: Grads<'_>) -> BTreeMap<String, (Vec<f32>, Vec<usize>)> {
    let mut v = Named { grads, path: Vec::new(), out: BTreeMap::new() };
    model.visit(&mut v);
    v.out
}
