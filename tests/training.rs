//! End-to-end training on generated data: the loss falls, and a run killed
//! after a checkpoint and resumed ends where an uninterrupted one does.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use ramdepth_model::RamDepth;
use ramdepth_train::checkpoint::{load_checkpoint_model, step_checkpoints};
use ramdepth_train::config::RunConfig;
use ramdepth_train::trainer::{train, StartOptions};

fn config(dir: &Path, data: &Path, name: &str, steps: usize, checkpoint_every: usize) -> RunConfig {
    let text = format!(
        r#"
name = "{name}"
device = "flex"
output_dir = "{out}"
seed = 7
[model]
preset = "tiny"
[data]
kind = "blendedmvs"
root = "{data}"
height = 64
width = 80
sources = 2
iterations = 4
val_iterations = 4
val_samples = 2
workers = 2
[data.generate]
scenes = 3
views = 5
height = 64
width = 80
seed = 3
scene = "room"
[optim]
lr = 1e-3
weight_decay = 1e-5
beta1 = 0.9
beta2 = 0.999
eps = 1e-8
clip_norm = 1.0
gamma = 0.8
[train]
steps = {steps}
val_every = 1000
checkpoint_every = {checkpoint_every}
keep_last = 10
log_every = 1
"#,
        out = dir.display(),
        data = data.display()
    );
    RunConfig::from_toml(&text, Path::new("test.toml")).unwrap()
}

fn run(cfg: &RunConfig, options: StartOptions) -> ramdepth_train::trainer::TrainReport {
    let model_config = cfg.model.resolve().unwrap();
    let (mut source, val) = ramdepth_train::data::prepare(&cfg.data, 1, cfg.seed, &Device::flex()).unwrap();
    train(cfg, &model_config, &mut source, &val, &StartOptions { quiet: true, ..options }).unwrap()
}

fn losses(run_dir: &Path) -> Vec<f64> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["loss"].as_f64())
        .collect()
}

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
fn loss_falls_well_below_its_start() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), &tmp.path().join("data"), "falls", 60, 60);
    let report = run(&cfg, StartOptions::default());
    assert_eq!(report.steps, 60);
    let l = losses(&cfg.run_dir());
    assert_eq!(l.len(), 60, "one logged loss per step");
    let first: f64 = l[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(last < 0.6 * first, "loss went from {first:.4} to {last:.4}");
}

#[test]
fn killed_and_resumed_run_matches_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let whole = config(tmp.path(), &data, "whole", 12, 4);
    run(&whole, StartOptions::default());
    let split = config(tmp.path(), &data, "split", 12, 4);
    // Killed right after the checkpoint of step 8 ...
    let first = run(&split, StartOptions { stop_after: Some(8), ..Default::default() });
    assert_eq!(first.steps, 8);
    // ... then resumed.
    let second = run(&split, StartOptions { resume: true, ..Default::default() });
    assert_eq!(second.steps, 12);

    let device = Device::flex();
    let mc = whole.model.resolve().unwrap();
    let a = load_checkpoint_model(step_checkpoints(&whole.run_dir().join("checkpoints")).last().unwrap(), &mc, &device).unwrap();
    let b = load_checkpoint_model(step_checkpoints(&split.run_dir().join("checkpoints")).last().unwrap(), &mc, &device).unwrap();
    for ((name, x), (_, y)) in parameters(&a).iter().zip(parameters(&b).iter()) {
        let diff = x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(diff <= 1e-6, "{name} differs by {diff} between the uninterrupted and the resumed run");
    }
    assert_eq!(losses(&whole.run_dir()), losses(&split.run_dir()), "the same losses step by step");
    // Resuming a finished run does nothing more; starting over an existing run is refused.
    let again = std::panic::catch_unwind(|| {
        let model_config = split.model.resolve().unwrap();
        let (mut s, v) = ramdepth_train::data::prepare(&split.data, 1, split.seed, &Device::flex()).unwrap();
        train(&split, &model_config, &mut s, &v, &StartOptions { quiet: true, ..Default::default() }).map(|_| ())
    });
    assert!(matches!(again, Ok(Err(_))), "a second fresh start over existing checkpoints must be refused");
}
