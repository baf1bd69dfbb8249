//! An exponential moving average of the weights (Polyak averaging), for
//! validation and the `best` checkpoint.
//!
//! With batch 1, each AdamW step moves the weights a full learning rate
//! along one sample's gradient, so the weights at any given step carry that
//! noise: on the sample scenes, validation moved by a large part of its
//! value within 100 steps (BENCHMARKS.md, "Training runs"). The average
//! over the last ~1/(1 − decay) steps is a steadier model. burn visits
//! BatchNorm's running statistics as float parameters, so they are averaged
//! too (as timm's `ModelEmaV2` averages every buffer).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;
use ramdepth_model::RamDepth;

/// The averaged weights and running statistics, flattened, in the model's
/// visiting order, on the model's inner (non-autodiff) device.
#[derive(Clone, Debug)]
pub struct WeightAverage {
    decay: f64,
    values: Vec<Tensor<1>>,
}

impl WeightAverage {
    /// Starts the average at `model`'s weights.
    pub fn new(model: &RamDepth, decay: f64) -> Self {
        assert!((0.0..1.0).contains(&decay), "EMA decay {decay} outside [0, 1)");
        Self { decay, values: flat_parameters(&model.valid()) }
    }

    /// Folds in the weights after a step: a ← d·a + (1 − d)·w.
    pub fn update(&mut self, model: &RamDepth) {
        let d = self.decay;
        for (a, w) in self.values.iter_mut().zip(flat_parameters(&model.valid())) {
            *a = a.clone().mul_scalar(d).add(w.mul_scalar(1.0 - d));
        }
    }

    /// `model` (on its inner device) with the averaged values.
    pub fn averaged(&self, model: &RamDepth) -> RamDepth {
        model.valid().map(&mut Replace { values: self.values.iter() })
    }
}

fn flat_parameters(model: &RamDepth) -> Vec<Tensor<1>> {
    struct Collect(Vec<Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let value = param.val();
            let n = value.shape().num_elements();
            self.0.push(value.reshape([n]));
        }
    }
    let mut c = Collect(Vec::new());
    model.visit(&mut c);
    c.0
}

struct Replace<'a> {
    values: std::slice::Iter<'a, Tensor<1>>,
}

impl ModuleMapper for Replace<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let value = self.values.next().expect("an averaged value for every parameter").clone();
        param.map(|w| value.reshape(w.shape()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use ramdepth_model::RamDepthConfig;

    fn first_weight(model: &RamDepth) -> Vec<f32> {
        model.update.head1.weight.val().try_to_vec_as::<f32>().unwrap()
    }

    #[test]
    fn the_average_follows_the_weights_by_the_decay() {
        let device = Device::flex().autodiff();
        let config = RamDepthConfig::tiny();
        let start = config.init(&device);
        let mut ema = WeightAverage::new(&start, 0.75);
        // Untouched, the average is the model itself.
        assert_eq!(first_weight(&ema.averaged(&start)), first_weight(&start));
        // Two updates towards weights w: a = 0.75²·w₀ + (1 − 0.75²)·w.
        let moved = start.clone().map(&mut Shift(1.0));
        ema.update(&moved);
        ema.update(&moved);
        let (w0, w, a) = (first_weight(&start), first_weight(&moved), first_weight(&ema.averaged(&moved)));
        for ((w0, w), a) in w0.iter().zip(&w).zip(&a) {
            let expected = 0.5625 * w0 + 0.4375 * w;
            assert!((a - expected).abs() < 1e-6, "{a} vs {expected}");
        }
        // Every parameter is averaged, and the result lives off the autodiff device.
        let averaged = ema.averaged(&moved);
        assert!(!averaged.update.head1.weight.val().device().is_autodiff());
        assert_eq!(averaged.num_params(), start.num_params());
    }

    struct Shift(f64);
    impl ModuleMapper for Shift {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let s = self.0;
            param.map(|w| w.add_scalar(s))
        }
    }
}
