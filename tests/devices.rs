//! Data-parallel training: two replicas of the CPU device, each with a
//! batch of one, compute the same updates as one device with a batch of
//! two (their BatchNorms share the whole batch's statistics, and the loss
//! is the whole batch's), also when the run is killed and resumed between.
//!
//! Tolerances: the gradients of one step within 1e-5 relative L2; after
//! 20 steps every weight and running statistic within 1e-5 relative L2.
//! The two runs sum in other orders (each replica's per-channel sums, the
//! gradients gathered from two replicas), so they agree to rounding, not
//! bit for bit, and training amplifies rounding: at the test config's
//! usual lr of 1e-3 one device alone ends 1.6e-2 apart (relative L2) after
//! 20 steps on its two kernel paths (oneDNN's convolutions or the crate's
//! own), which differ only in rounding; at 1e-4, 8.8e-6; at 1e-5, 1.3e-6.
//! So the 20-step comparison trains at lr 1e-5, where the replicas end
//! 1.4e-6 from one device (4.1e-6 on the crate's own kernels); with each
//! replica's BatchNorm on its own share instead they end 1.1e-2 away and
//! one step's gradients 0.39. That leaves out, in the 20-step comparison, the parameters
//! whose gradient is zero in exact arithmetic: the biases of convolutions
//! that feed a BatchNorm, which subtracts them again. Their gradient is
//! rounding noise (about 1e-9 of the others), and Adam divides by its own
//! scale, so they take steps of about lr in the noise's direction, which no
//! two summation orders share; the network's function does not depend on
//! them. One rayon thread, as in the resume tests, so that the resumed run
//! reduces in the same order as the uninterrupted one.

use std::collections::{BTreeMap, BTreeSet};

use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use ramdepth_model::{RamDepth, RamDepthConfig, Views};
use ramdepth_tests::{logged_losses, one_rayon_thread, train_quietly, training_config};
use ramdepth_train::checkpoint::{load_checkpoint_model, step_checkpoints};
use ramdepth_train::config::{Devices, RunConfig};
use ramdepth_train::grads::named_step_gradients;
use ramdepth_train::replicas::{split, step_gradients};
use ramdepth_train::trainer::{Batch, StartOptions};

const STEPS: usize = 20;

fn config(tmp: &std::path::Path, name: &str, batch_size: usize, devices: usize) -> RunConfig {
    let mut c = training_config(tmp, &tmp.join("data"), name, STEPS, 5);
    c.train.batch_size = batch_size;
    c.train.devices = Devices::Count(devices);
    c.train.val_every = 10;
    c.optim.lr = 1e-5;
    c
}

fn final_weights(config: &RunConfig) -> RamDepth {
    let mc = config.model.resolve().unwrap();
    let last = step_checkpoints(&config.run_dir().join("checkpoints")).pop().expect("a final checkpoint");
    load_checkpoint_model(&last, &mc, &Device::flex()).unwrap()
}

/// Every float of a model (weights and running statistics) by name.
fn named_parameters(model: &RamDepth) -> BTreeMap<String, Vec<f32>> {
    use burn::module::{Module, ModuleVisitor, Param};
    #[derive(Default)]
    struct Named(Vec<String>, BTreeMap<String, Vec<f32>>);
    impl ModuleVisitor for Named {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.1.insert(self.0.join("."), p.val().try_to_vec_as::<f32>().unwrap());
        }
    }
    let mut named = Named::default();
    model.visit(&mut named);
    named.1
}

/// ‖a − b‖ / ‖b‖ over the named arrays of both, but those in `skip`.
fn relative_l2(a: &BTreeMap<String, Vec<f32>>, b: &BTreeMap<String, Vec<f32>>, skip: &BTreeSet<String>) -> f64 {
    let (mut diff, mut norm) = (0.0f64, 0.0f64);
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (name, x) in a.iter().filter(|(n, _)| !skip.contains(*n)) {
        for (p, q) in x.iter().zip(&b[name]) {
            diff += ((p - q) as f64).powi(2);
            norm += (*q as f64).powi(2);
        }
    }
    (diff / norm).sqrt()
}

/// Two random samples of 32×40 with two sources, as one batch.
fn two_samples(device: &Device) -> Batch {
    let (a, b) = (Views::random(2, 32, 40, device), Views::random(2, 32, 40, device));
    let views = Views {
        reference: Tensor::cat(vec![a.reference, b.reference], 0),
        sources: Tensor::cat(vec![a.sources, b.sources], 0),
        intrinsics: Tensor::cat(vec![a.intrinsics, b.intrinsics], 0),
        poses: Tensor::cat(vec![a.poses, b.poses], 0),
        cameras: None,
    };
    Batch { views, gt: Tensor::random([2, 1, 32, 40], Distribution::Uniform(1.0, 3.0), device) }
}

/// One step's gradients on one device and on two replicas, by name.
fn one_step(seed: u64) -> (Grads, Grads) {
    let device = Device::flex().autodiff();
    device.seed(seed);
    let model = RamDepthConfig::tiny().init(&device);
    let batch = two_samples(&device);
    let copy = Batch { views: batch.views.clone(), gt: batch.gt.clone() };
    let one = step_gradients(&model, vec![batch], std::slice::from_ref(&device), 2, 0.8).ok().unwrap();
    let pair = [device.clone(), device.clone()];
    let two = step_gradients(&model, split(copy, &pair).ok().unwrap(), &pair, 2, 0.8).ok().unwrap();
    let named = |g: &GradientsParams| named_step_gradients(&model, g).into_iter().map(|(k, (v, _))| (k, v)).collect();
    (named(&one.grads), named(&two.grads))
}

type Grads = BTreeMap<String, Vec<f32>>;

/// The parameters whose gradient is zero up to rounding (≤ 1e-6 of the
/// largest): the biases that a BatchNorm subtracts again.
fn zero_gradient_parameters() -> BTreeSet<String> {
    let (grads, _) = one_step(11);
    let largest = grads.values().flatten().fold(0.0f32, |m, g| m.max(g.abs()));
    let zero: BTreeSet<String> = grads.iter().filter(|(_, g)| g.iter().all(|v| v.abs() <= 1e-6 * largest)).map(|(k, _)| k.clone()).collect();
    assert!(!zero.is_empty() && zero.iter().all(|k| k.ends_with(".bias")), "{zero:?}");
    zero
}

#[test]
fn one_steps_gradients_agree() {
    let _serial = one_rayon_thread();
    let (one, two) = one_step(3);
    let d = relative_l2(&two, &one, &BTreeSet::new());
    assert!(d <= 1e-5, "gradients of two replicas {d:.2e} relative L2 from one device's");
}

/// The weights a run starts from (its seed's initialisation).
fn initial_weights(config: &RunConfig) -> RamDepth {
    let device = Device::flex().autodiff();
    device.seed(config.seed);
    config.model.resolve().unwrap().init(&device)
}

#[test]
fn two_replicas_of_batch_one_train_as_one_device_of_batch_two() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    let one = config(tmp.path(), "one-device", 2, 1);
    train_quietly(&one, StartOptions::default());
    let two = config(tmp.path(), "two-replicas", 1, 2);
    assert_eq!(two.effective_batch(), 2);
    train_quietly(&two, StartOptions::default());
    let resumed = config(tmp.path(), "two-replicas-resumed", 1, 2);
    train_quietly(&resumed, StartOptions { stop_after: Some(STEPS / 2), ..Default::default() });
    train_quietly(&resumed, StartOptions { resume: true, ..Default::default() });

    let skip = zero_gradient_parameters();
    let weights = |c: &RunConfig| named_parameters(&final_weights(c));
    let reference = weights(&one);
    // The running statistics move most; the weights too, by more than the
    // tolerance, or the comparison would show nothing.
    let moved = relative_l2(&reference, &named_parameters(&initial_weights(&one)), &skip);
    let statistics: BTreeSet<String> = reference.keys().filter(|k| k.contains("running_")).cloned().collect();
    let weights_moved = relative_l2(&reference, &named_parameters(&initial_weights(&one)), &skip.union(&statistics).cloned().collect());
    assert!(weights_moved > 1e-4, "the weights moved by only {weights_moved:.2e}: the comparison would show nothing");
    for run in [&two, &resumed] {
        let d = relative_l2(&weights(run), &reference, &skip);
        assert!(d <= 1e-5, "{}: {d:.2e} relative L2 from one device × batch 2 (the weights moved {moved:.2e})", run.name);
    }
    let losses = |c: &RunConfig| logged_losses(&c.run_dir());
    assert_eq!(losses(&one).len(), STEPS);
    for run in [&two, &resumed] {
        for (step, (a, b)) in losses(run).iter().zip(losses(&one)).enumerate() {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1e-3), "{}: step {} loss {a} against {b}", run.name, step + 1);
        }
    }
    // Killed and resumed, the replicas end where the uninterrupted ones do.
    let d = relative_l2(&weights(&resumed), &weights(&two), &BTreeSet::new());
    assert!(d <= 1e-6, "resumed two-replica run: {d:.2e} from the uninterrupted one");
}

/// A batch that does not split evenly is refused with the counts.
#[test]
fn uneven_shares_are_refused() {
    let device = Device::flex().autodiff();
    let mut views = Views::random(2, 32, 40, &device);
    views.reference = Tensor::cat(vec![views.reference.clone(); 3], 0);
    let batch = Batch { gt: Tensor::ones([3, 1, 32, 40], &device), views };
    let e = split(batch, &[device.clone(), device]).err().expect("an error");
    assert!(e.to_string().contains("3 items") && e.to_string().contains("2 devices"), "{e}");
}
