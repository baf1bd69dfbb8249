//! A run killed after a checkpoint and resumed ends where an uninterrupted
//! one does.
//!
//! Bitwise reproducibility needs a fixed reduction order: flex's
//! rayon-parallel reductions split work by stealing, so two runs on a busy
//! pool may round differently. This binary (of its own, so no other test
//! shares the pool) pins rayon to one thread; resuming itself adds no
//! difference at all.

use burn::module::Module;
use burn::tensor::Device;
use ramdepth_model::RamDepth;
use ramdepth_tests::{logged_losses, train_quietly, training_config};
use ramdepth_train::checkpoint::{load_checkpoint_average, load_checkpoint_model, step_checkpoints};
use ramdepth_train::trainer::{train, StartOptions};

fn parameters(model: &RamDepth) -> Vec<(String, Vec<f32>)> {
    ramdepth_model::weights::state_shapes(model).keys().cloned().zip(flat(model)).collect()
}

fn flat(model: &RamDepth) -> Vec<Vec<f32>> {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;
    struct V(Vec<Vec<f32>>);
    impl ModuleVisitor for V {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.push(p.val().try_to_vec_as::<f32>().unwrap());
        }
    }
    let mut v = V(Vec::new());
    model.visit(&mut v);
    v.0
}

#[test]
fn killed_and_resumed_run_matches_an_uninterrupted_one() {
    rayon::ThreadPoolBuilder::new().num_threads(1).build_global().expect("the first use of rayon in this binary");
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // With a moving average of the weights, which must survive the kill too.
    let mut whole = training_config(tmp.path(), &data, "whole", 12, 4);
    whole.train.ema_decay = Some(0.8);
    train_quietly(&whole, StartOptions::default());
    let mut split = training_config(tmp.path(), &data, "split", 12, 4);
    split.train.ema_decay = Some(0.8);
    // Killed right after the checkpoint of step 8 ...
    let first = train_quietly(&split, StartOptions { stop_after: Some(8), ..Default::default() });
    assert_eq!(first.steps, 8);
    // ... then resumed.
    let second = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
    assert_eq!(second.steps, 12);

    let device = Device::flex();
    let mc = whole.model.resolve().unwrap();
    let last = |c: &ramdepth_train::config::RunConfig| step_checkpoints(&c.run_dir().join("checkpoints")).pop().unwrap();
    let a = load_checkpoint_model(&last(&whole), &mc, &device).unwrap();
    let b = load_checkpoint_model(&last(&split), &mc, &device).unwrap();
    let a_avg = load_checkpoint_average(&last(&whole), &mc, &device).unwrap().expect("the average is checkpointed");
    let b_avg = load_checkpoint_average(&last(&split), &mc, &device).unwrap().expect("the average is checkpointed");
    for (what, a, b) in [("weights", &a, &b), ("averaged weights", &a_avg, &b_avg)] {
        for ((name, x), (_, y)) in parameters(a).iter().zip(parameters(b).iter()) {
            let diff = x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
            assert!(diff <= 1e-6, "{what}: {name} differs by {diff} between the uninterrupted and the resumed run");
        }
    }
    // The average lags the weights (decay 0.8 over 12 steps).
    let lag = parameters(&a)
        .iter()
        .zip(parameters(&a_avg).iter())
        .map(|((_, x), (_, y))| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max))
        .fold(0.0f32, f32::max);
    assert!(lag > 1e-4, "the averaged weights equal the weights");
    assert_eq!(logged_losses(&whole.run_dir()), logged_losses(&split.run_dir()), "the same losses step by step");
    // Resuming a finished run does nothing more; starting over an existing run is refused.
    let again = std::panic::catch_unwind(|| {
        let model_config = split.model.resolve().unwrap();
        let (mut s, v) = ramdepth_train::data::prepare(&split.data, 1, split.seed, &Device::flex()).unwrap();
        train(&split, &model_config, &mut s, &v, &StartOptions { quiet: true, ..Default::default() }).map(|_| ())
    });
    assert!(matches!(again, Ok(Err(_))), "a second fresh start over existing checkpoints must be refused");
}
