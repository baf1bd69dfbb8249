//! Gradients by parameter name.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};

/// Visits parameters with their dotted interchange path.
struct Named<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    out: BTreeMap<String, (Vec<f32>, Vec<usize>)>,
}

impl ModuleVisitor for Named<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = param.val().grad(self.grads) {
            let data = g.try_to_vec_as::<f32>().expect("f32 gradient");
            self.out.insert(self.path.join("."), (data, g.dims().to_vec()));
        }
    }
}

/// Host copies of every parameter gradient, keyed by interchange name.
pub fn named_gradients<M: Module>(model: &M, grads: &Gradients) -> BTreeMap<String, (Vec<f32>, Vec<usize>)> {
    let mut v = Named { grads, path: Vec::new(), out: BTreeMap::new() };
    model.visit(&mut v);
    v.out
}
