//! Helpers shared by the cross-crate tests.

use std::path::{Path, PathBuf};

use ramdepth_train::config::RunConfig;
use ramdepth_train::trainer::{train, StartOptions, TrainReport};

use burn::tensor::{Device, Tensor, TensorData};
use safetensors::SafeTensors;

/// The parity fixture: `$RAMDEPTH_FIXTURE`, else the repository's
/// `tests/fixtures/parity_tiny.safetensors` (see `tests/fixtures/README.md`).
pub fn fixture_path() -> PathBuf {
    if let Ok(p) = std::env::var("RAMDEPTH_FIXTURE") {
        return PathBuf::from(p);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/parity_tiny.safetensors")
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

/// [`ramdepth_model::Views::random`], under the name the tests use.
pub fn random_views(sources: usize, height: usize, width: usize, device: &Device) -> ramdepth_model::Views {
    ramdepth_model::Views::random(sources, height, width, device)
}

/// Largest |a − b| / max(1, |b|) over all elements, after checking shapes.
pub fn max_abs_error<const D: usize>(actual: &Tensor<D>, expected: &[f32], shape: &[usize]) -> f32 {
    assert_eq!(actual.dims().to_vec(), shape.to_vec(), "shape");
    host(actual)
        .iter()
        .zip(expected)
        .map(|(a, b)| {
            let e = (a - b).abs() / b.abs().max(1.0);
            if e.is_nan() {
                f32::INFINITY
            } else {
                e
            }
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
/// `wgpu` feature, cuda (GPU 0) with the `cuda` feature.
pub fn devices() -> Vec<(&'static str, Device)> {
    let mut names = vec!["flex", "ndarray"];
    if cfg!(feature = "wgpu") {
        names.push("wgpu");
    }
    if cfg!(feature = "cuda") {
        names.push("cuda");
    }
    names.into_iter().map(|n| (n, ramdepth_runtime::device_by_name(n).unwrap())).collect()
}

/// Runs `check` on every device of [`devices`] with every path the model's
/// seam can choose there (`Ops::available`: burn's own operations
/// everywhere; on flex also the flex kernels and, where oneDNN loads,
/// oneDNN's), so that every path meets the same tolerances. `check` gets
/// the device and the path; under autodiff it makes its `Ops` with
/// `Ops::new(&device.autodiff(), ..)`.
pub fn for_each_device(mut check: impl FnMut(&str, Device, ramdepth_model::Path)) {
    configure_onednn();
    for (name, device) in devices() {
        for ops in ramdepth_model::Ops::available(&device, burn::tensor::DType::F32) {
            check(&format!("{name} ({})", ops.path().name()), device.clone(), ops.path());
        }
    }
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
    // The run's device first, as the CLI does: its precision is fixed by
    // the first tensor made on it, and the data are tensors.
    let device = cfg.inner_device().unwrap();
    let (mut source, val) = ramdepth_train::data::prepare(&cfg.data, cfg.effective_batch(), cfg.seed, &device).unwrap();
    train(cfg, &model_config, &mut source, &val, &StartOptions { quiet: true, ..options }).unwrap()
}

/// Every float the model visits (weights and BatchNorm running statistics),
/// tensor by tensor in visiting order.
pub fn flat_parameters(model: &ramdepth_model::RamDepth) -> Vec<Vec<f32>> {
    use burn::module::{Module, ModuleVisitor, Param};
    struct Flat(Vec<Vec<f32>>);
    impl ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.push(p.val().try_to_vec_as::<f32>().unwrap());
        }
    }
    let mut flat = Flat(Vec::new());
    model.visit(&mut flat);
    flat.0
}

/// The per-step losses of a run's metrics log.
pub fn logged_losses(run_dir: &Path) -> Vec<f64> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["loss"].as_f64())
        .collect()
}

/// The tiny model with the fixture's `weights.*`.
pub fn fixture_model(fx: &Fixture, device: &Device) -> ramdepth_model::RamDepth {
    let mut model = ramdepth_model::RamDepthConfig::tiny().init(device);
    let weights = strip_prefix(fx, "weights.");
    ramdepth_model::weights::load_safetensors_bytes(&mut model, weights, "fixture weights").expect("fixture weights load");
    model
}

/// The fixture's `weights.*` entries as a state dict of their own.
pub fn strip_prefix(fx: &Fixture, prefix: &str) -> Vec<u8> {
    let tensors: Vec<(String, Vec<f32>, Vec<usize>)> = fx
        .keys()
        .into_iter()
        .filter_map(|k| k.strip_prefix(prefix).map(|s| (k.clone(), s.to_string())))
        .map(|(k, name)| {
            let (data, shape) = fx.array(&k);
            (name, data, shape)
        })
        .collect();
    safetensors_f32(&tensors)
}

/// Serialises f32 tensors as safetensors.
pub fn safetensors_f32(tensors: &[(String, Vec<f32>, Vec<usize>)]) -> Vec<u8> {
    let bytes: Vec<Vec<u8>> = tensors.iter().map(|(_, d, _)| d.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, _, s), b)| (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, &None).unwrap()
}

/// The fixture's input views.
pub fn fixture_views(fx: &Fixture, device: &Device) -> ramdepth_model::Views {
    ramdepth_model::Views {
        reference: fx.tensor("input.reference", device),
        sources: fx.tensor("input.sources", device),
        intrinsics: fx.tensor("input.intrinsics", device),
        poses: fx.tensor("input.poses", device),
        cameras: None,
    }
}

/// Writes f32 tensors as PyTorch does for `torch.save(state_dict, path)`
/// (zip container, pickle protocol 2, one storage per tensor), so the
/// `.pth` import is tested without PyTorch on the machine.
pub fn write_pth(path: &Path, tensors: &[(String, Vec<f32>, Vec<usize>)], top_level_key: Option<&str>) {
    use std::io::Write;
    fn string(p: &mut Vec<u8>, s: &str) {
        p.push(b'X');
        p.extend((s.len() as u32).to_le_bytes());
        p.extend(s.as_bytes());
    }
    fn int(p: &mut Vec<u8>, v: usize) {
        p.push(b'J');
        p.extend((v as i32).to_le_bytes());
    }
    fn ints_tuple(p: &mut Vec<u8>, vs: &[usize]) {
        p.push(b'(');
        vs.iter().for_each(|&v| int(p, v));
        p.push(b't');
    }
    let ordered_dict = |p: &mut Vec<u8>| {
        p.extend(b"ccollections\nOrderedDict\n)R");
    };
    let mut p = vec![0x80, 2];
    if let Some(k) = top_level_key {
        p.push(b'}');
        string(&mut p, k);
    }
    ordered_dict(&mut p);
    p.push(b'(');
    for (i, (name, _, shape)) in tensors.iter().enumerate() {
        string(&mut p, name);
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
        p.push(b'(');
        string(&mut p, "storage");
        p.extend(b"ctorch\nFloatStorage\n");
        string(&mut p, &i.to_string());
        string(&mut p, "cpu");
        int(&mut p, shape.iter().product());
        p.extend(b"tQ");
        int(&mut p, 0);
        ints_tuple(&mut p, shape);
        let strides: Vec<usize> = (0..shape.len()).map(|d| shape[d + 1..].iter().product()).collect();
        ints_tuple(&mut p, &strides);
        p.push(0x89); // False: requires_grad
        ordered_dict(&mut p);
        p.extend(b"tR");
    }
    p.push(b'u');
    if top_level_key.is_some() {
        p.push(b's');
    }
    p.push(b'.');
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut entry = |name: &str, bytes: &[u8]| {
        zip.start_file(format!("archive/{name}"), options).unwrap();
        zip.write_all(bytes).unwrap();
    };
    entry("data.pkl", &p);
    entry("byteorder", b"little");
    for (i, (_, data, _)) in tensors.iter().enumerate() {
        entry(&format!("data/{i}"), &data.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
    }
    entry("version", b"3\n");
    zip.finish().unwrap();
}

/// The state dict of a model as f32 (whatever its precision): (name,
/// values, shape) per tensor, sorted by name.
pub fn state_dict(model: &ramdepth_model::RamDepth) -> Vec<(String, Vec<f32>, Vec<usize>)> {
    use burn::store::ModuleSnapshot;
    let mut out: Vec<_> = model
        .collect(None, None, false)
        .iter()
        .map(|t| {
            let data = burn::store::bridge::to_data(t).unwrap().convert::<f32>();
            (t.name.clone(), data.try_to_vec::<f32>().unwrap(), t.shape.to_vec())
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// oneDNN configured as the test run's environment asks: the library file
/// `RAMDEPTH_ONEDNN_LIBRARY` names, if any (the re-run of
/// [`rerun_with_onednn3`] sets it). Call it before anything runs on flex in
/// a test that the re-run repeats.
pub fn configure_onednn() {
    use ramdepth_kernels::onednn;
    let settings = onednn::Settings { library: std::env::var_os("RAMDEPTH_ONEDNN_LIBRARY").map(Into::into), ..Default::default() };
    if let Err(current) = onednn::configure(settings.clone()) {
        panic!("oneDNN was configured as {current:?} before this test could ask for {settings:?}");
    }
}

/// Whether the run requires oneDNN (`RAMDEPTH_REQUIRE_ONEDNN=1`, which
/// `.ci/run` sets after installing it): its tests then fail instead of
/// being skipped where the library does not load.
pub fn onednn_required() -> bool {
    std::env::var("RAMDEPTH_REQUIRE_ONEDNN").is_ok_and(|v| v == "1")
}

/// Re-runs this test binary's tests matching `filter` against oneDNN 3.x,
/// required: the library that `RAMDEPTH_ONEDNN3_LIBRARY` names (where
/// `.ci/run` unpacks PyPI's `onednn-cpu-gomp` beside the system's 2.x).
/// Returns the re-run's output; `None` where no such library is named, or
/// in the re-run itself. Panics if the re-run fails.
pub fn rerun_with_onednn3(filter: &str) -> Option<String> {
    let library = std::env::var_os("RAMDEPTH_ONEDNN3_LIBRARY")?;
    if std::env::var_os("RAMDEPTH_ONEDNN3_RERUN").is_some() {
        return None;
    }
    let out = std::process::Command::new(std::env::current_exe().expect("this test binary"))
        .args([filter, "--nocapture"])
        .env("RAMDEPTH_ONEDNN_LIBRARY", &library)
        .env("RAMDEPTH_REQUIRE_ONEDNN", "1")
        .env("RAMDEPTH_ONEDNN3_RERUN", "1")
        .output()
        .expect("re-running the tests");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the tests failed on {}:\n{text}", library.to_string_lossy());
    Some(text)
}

/// Pins rayon's global pool to one thread (the first time; it must be the
/// process's first use of rayon) and holds the process to one test at a
/// time while the guard lives: a model's initial weights come from the
/// device's random generator, which every thread of the process shares.
pub fn one_rayon_thread() -> std::sync::MutexGuard<'static, ()> {
    static ONCE: std::sync::Once = std::sync::Once::new();
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONCE.call_once(|| rayon::ThreadPoolBuilder::new().num_threads(1).build_global().expect("the first use of rayon in this binary"));
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}
