//! Helpers shared by the cross-crate tests.

use std::path::{Path, PathBuf};

use ramdepth_train::config::RunConfig;
use ramdepth_train::trainer::{train, StartOptions, TrainReport};

use burn::tensor::{Device, Tensor, TensorData};
use safetensors::SafeTensors;

/// The parity fixture: `$RAMDEPTH_FIXTURE`, else `../shared/fixtures/`
/// beside the checkout.
pub fn fixture_path() -> PathBuf {
    if let Ok(p) = std::env::var("RAMDEPTH_FIXTURE") {
        return PathBuf::from(p);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/parity_tiny.safetensors")
}

/// The fixture's bytes; a missing fixture fails the test loudly.
pub fn fixture_bytes() -> Vec<u8> {
    let path = fixture_path();
    std::fs::read(&path).unwrap_or_else(|e| panic!("parity fixture {}: {e}", path.display()))
}

pub struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    pub fn load() -> Self {
        Self { bytes: fixture_bytes() }
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("fixture is safetensors")
    }

    pub fn bytes(&self) -> Vec<u8> {
        self.bytes.clone()
    }

    pub fn keys(&self) -> Vec<String> {
        self.st().names().into_iter().map(|s| s.to_string()).collect()
    }

    /// An f32 array and its shape.
    pub fn array(&self, key: &str) -> (Vec<f32>, Vec<usize>) {
        let st = self.st();
        let view = st.tensor(key).unwrap_or_else(|_| panic!("fixture has no key {key}"));
        assert_eq!(view.dtype(), safetensors::Dtype::F32, "{key} is not f32");
        let data = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        (data, view.shape().to_vec())
    }

    pub fn int(&self, key: &str) -> i64 {
        let st = self.st();
        let view = st.tensor(key).expect("int key");
        i64::from_le_bytes(view.data()[..8].try_into().unwrap())
    }

    pub fn tensor<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D> {
        let (data, shape) = self.array(key);
        Tensor::from_data(TensorData::new(data, shape), device)
    }
}

/// Host copy of a tensor.
pub fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.try_to_vec_as::<f32>().unwrap()
}

/// Largest |a − b| / max(1, |b|) over all elements, after checking shapes.
pub fn max_abs_error<const D: usize>(actual: &Tensor<D>, expected: &[f32], shape: &[usize]) -> f32 {
    assert_eq!(actual.dims().to_vec(), shape.to_vec(), "shape");
    host(actual)
        .iter()
        .zip(expected)
        .map(|(a, b)| {
            let e = (a - b).abs() / b.abs().max(1.0);
            if e.is_nan() { f32::INFINITY } else { e }
        })
        .fold(0.0, f32::max)
}

/// ‖a − b‖₂ / ‖b‖₂.
pub fn relative_l2(actual: &[f32], expected: &[f32]) -> f32 {
    assert_eq!(actual.len(), expected.len());
    let num: f64 = actual.iter().zip(expected).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
    let den: f64 = expected.iter().map(|b| (*b as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt() as f32
}

/// The devices a parity run covers: flex and ndarray always, wgpu with the
/// `wgpu` feature.
pub fn devices() -> Vec<(&'static str, Device)> {
    let mut names = vec!["flex", "ndarray"];
    if cfg!(feature = "wgpu") {
        names.push("wgpu");
    }
    names.into_iter().map(|n| (n, ramdepth_model::device_by_name(n).unwrap())).collect()
}

/// A tiny-model run on a generated 3-scene dataset, for the training tests.
pub fn training_config(dir: &Path, data: &Path, name: &str, steps: usize, checkpoint_every: usize) -> RunConfig {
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

/// Prepares the data and trains without a progress bar.
pub fn train_quietly(cfg: &RunConfig, options: StartOptions) -> TrainReport {
    let model_config = cfg.model.resolve().unwrap();
    let (mut source, val) = ramdepth_train::data::prepare(&cfg.data, 1, cfg.seed, &Device::flex()).unwrap();
    train(cfg, &model_config, &mut source, &val, &StartOptions { quiet: true, ..options }).unwrap()
}

/// The per-step losses of a run's metrics log.
pub fn logged_losses(run_dir: &Path) -> Vec<f64> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["loss"].as_f64())
        .collect()
}

