//! The TOML run description of `ramdepth train` (see `configs/`). Unknown
//! keys and wrong types are errors naming the file, line and key.

use std::path::{Path, PathBuf};

use ramdepth_model::RamDepthConfig;
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, InvalidValue, TrainError};
use crate::schedule::Schedule;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name; the run folder is `output_dir/name`.
    pub name: String,
    /// Backend: flex, ndarray or wgpu.
    #[serde(default = "default_device")]
    pub device: String,
    /// Float precision: `f32` (default), `bf16` or `f16`, where the device
    /// computes in it: the type of the learned features. The weights, their
    /// gradients and AdamW's state stay f32, and so do the parts the
    /// precision policy keeps there (`ramdepth_model::precision`).
    #[serde(default)]
    pub precision: Precision,
    #[serde(default = "default_output")]
    pub output_dir: PathBuf,
    #[serde(default)]
    pub seed: u64,
    pub model: ModelSection,
    pub data: DataSection,
    #[serde(default)]
    pub optim: OptimSection,
    #[serde(default)]
    pub schedule: Schedule,
    pub train: TrainSection,
}

/// The float type a run computes in (closed set: a typo is a parse error
/// naming the key and the choices).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
    F16,
}

impl Precision {
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The model presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The published network.
    Paper,
    /// The small network of the parity fixture and the tests.
    Tiny,
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Preset::Paper => "paper",
            Preset::Tiny => "tiny",
        })
    }
}

/// A preset plus overrides of its fields.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `paper` or `tiny`.
    pub preset: Preset,
    pub deformable: Option<bool>,
    pub convex_upsampling: Option<bool>,
    pub radius: Option<usize>,
    /// The depth head's bias at initialisation (see `RamDepthConfig::initial_step`).
    pub initial_step: Option<f64>,
    /// The lookup window's frame: `image` (the paper) or `epipolar`.
    pub window: Option<ramdepth_model::window::Window>,
    /// With `window = "epipolar"`: the along-axis spacing as the pixel shift
    /// of this relative depth change (0 < x ≤ 1); one pixel when left out.
    pub epipolar_step: Option<f64>,
}

impl ModelSection {
    pub fn resolve(&self) -> Result<RamDepthConfig, InvalidValue> {
        let mut c = match self.preset {
            Preset::Paper => RamDepthConfig::paper(),
            Preset::Tiny => RamDepthConfig::tiny(),
        };
        if let Some(v) = self.deformable {
            c.deformable = v;
        }
        if let Some(v) = self.convex_upsampling {
            c.convex_upsampling = v;
        }
        if let Some(v) = self.radius {
            c.radius = v;
        }
        if let Some(v) = self.initial_step {
            if !v.is_finite() {
                return Err(InvalidValue(format!("model.initial_step is {v}, expected a finite number")));
            }
            c.initial_step = Some(v);
        }
        // The image window is the preset's `None`, so that configs naming it
        // match checkpoints from before the option.
        if self.window == Some(ramdepth_model::window::Window::Epipolar) {
            c.window = self.window;
        }
        if let Some(v) = self.epipolar_step {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(InvalidValue(format!("model.epipolar_step is {v}, expected 0 < x ≤ 1")));
            }
            if c.window != Some(ramdepth_model::window::Window::Epipolar) {
                return Err(InvalidValue("model.epipolar_step needs window = \"epipolar\"".into()));
            }
            c.epipolar_step = Some(v);
        }
        Ok(c)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    Blendedmvs,
    Dtu,
    Tartanair,
    Unreal,
    /// Posed photos with depth files, found by what the root holds: a
    /// nerfstudio `transforms.json` with `depth_file_path`, a posed video
    /// folder with `depth/`, or a COLMAP model with `depth_gt/`; the root is
    /// one scene or a folder of scenes. Splits: `all`, or scene folders by
    /// name (comma-separated).
    Posed,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    pub kind: DatasetKind,
    /// Dataset root in its original layout (relative paths are relative to
    /// the current directory).
    pub root: PathBuf,
    #[serde(default = "default_train_split")]
    pub train_split: String,
    #[serde(default = "default_val_split")]
    pub val_split: String,
    /// Training resolution (multiples of 8); samples are resized to it.
    pub height: usize,
    pub width: usize,
    /// Source views per sample.
    pub sources: usize,
    /// Refinement iterations in training.
    pub iterations: usize,
    /// Iterations at validation (default: 10 cycles over the sources).
    pub val_iterations: Option<usize>,
    /// Validate on at most this many samples.
    pub val_samples: Option<usize>,
    /// With `val_split = "holdout"`: every this-many-th scene of the
    /// training split (in name order) is held out for validation.
    #[serde(default = "default_holdout_every")]
    pub holdout_every: usize,
    /// Allow a validation split that shares scenes with the evaluation
    /// protocol's (refused by default on real datasets: `best` is chosen
    /// on validation).
    #[serde(default)]
    pub validate_on_eval_scenes: bool,
    /// Also validate with each sample's source images swapped for another
    /// scene's (cameras kept): only a gap between the two errors shows the
    /// model matches views rather than guessing from the reference alone.
    #[serde(default)]
    pub val_foreign: bool,
    /// UnrealStereo4K: `stereo` trains on the frame's other camera as the
    /// one source (`sources` must then be 1).
    #[serde(default)]
    pub protocol: Protocol,
    /// UnrealStereo4K: train on RAMDepth's quarter-resolution copy (PNG
    /// disparity, K at 4× the image size) instead of the full-resolution
    /// npy; a generated dataset is then written that way.
    #[serde(default)]
    pub quarter_png: bool,
    /// Divide translations (and the ground truth) by the mean baseline.
    #[serde(default = "yes")]
    pub normalize_poses: bool,
    /// Random crop to `height × width` from the resized sample scaled by
    /// this factor (1.0 = no crop).
    #[serde(default = "one")]
    pub crop_scale: f64,
    /// Mirror training samples left–right (cameras with them) half the time.
    #[serde(default)]
    pub flip: bool,
    /// Colour jitter of training images: brightness, contrast and
    /// saturation factors in [1 − x, 1 + x] (0 = off; 0.2–0.4 typical).
    #[serde(default)]
    pub color_jitter: f64,
    /// Loader threads.
    #[serde(default = "default_workers")]
    pub workers: usize,
    /// Generate a synthetic dataset at `root` first if it does not exist.
    pub generate: Option<GenerateSection>,
}

/// Protocol of UnrealStereo4K.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Sources are other frames (every dataset).
    #[default]
    Video,
    /// One source, the other camera of the frame (in evaluation, metrics in
    /// disparity pixels).
    Stereo,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateSection {
    pub scenes: usize,
    pub views: usize,
    pub height: usize,
    pub width: usize,
    #[serde(default)]
    pub seed: u64,
    /// Scene kind of the synthetic writer (`room` or `ground-boxes`).
    #[serde(default = "default_scene_kind")]
    pub scene: String,
    /// Half-angle (radians) of the cone the views of a scene are placed in
    /// (BlendedMVS layout): the baseline relative to depth.
    #[serde(default = "default_spread")]
    pub spread: f64,
    /// BlendedMVS layout: how the views are placed, `orbit` (default: in
    /// the cone above), `ground-ring` (a camera on a mast above the ground
    /// of a ground-boxes scene, views on a small ring) or `ground-track`
    /// (the mast moved sideways along a line, sources to each view's right).
    #[serde(default = "default_rig")]
    pub rig: String,
    /// UnrealStereo4K layout: `[min, max]` of the stereo baseline per scene
    /// (scene units before the global scale); default a fixed 0.3.
    pub stereo_baseline: Option<[f64; 2]>,
    /// `[min, max]` of each scene's global scale, drawn log-uniformly
    /// (default: the layout's own, 0.1–100 for BlendedMVS). `[1, 1]` keeps
    /// every scene in one unit, so that depth can be read off appearance
    /// without pose normalisation.
    pub scale: Option<[f64; 2]>,
    /// A folder of photographs mapped onto most surfaces instead of
    /// procedural patterns (`datasets/textures` ships public-domain ones);
    /// relative paths are taken from the working directory, as `root` is.
    pub textures: Option<PathBuf>,
}

impl GenerateSection {
    /// The scene kind and rig, or an error naming the key.
    pub fn kind_and_rig(&self) -> Result<(ramdepth_synth::SceneKind, ramdepth_synth::Rig), InvalidValue> {
        let kind = self.scene.parse().map_err(|e: String| InvalidValue(format!("data.generate.scene: {e}")))?;
        let rig: ramdepth_synth::Rig = self.rig.parse().map_err(|e: String| InvalidValue(format!("data.generate.rig: {e}")))?;
        if rig.needs_ground() && kind != ramdepth_synth::SceneKind::GroundBoxes {
            return Err(InvalidValue(format!("data.generate.rig = \"{}\" needs scene = \"ground-boxes\"", self.rig)));
        }
        Ok((kind, rig))
    }
}

/// AdamW and the loss; a key left out takes the paper's value.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimSection {
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Global L2 norm the gradients are clipped to.
    pub clip_norm: f64,
    /// γ of the sequence loss.
    pub gamma: f64,
}

impl Default for OptimSection {
    /// The paper's recipe.
    fn default() -> Self {
        Self { lr: 1e-4, weight_decay: 1e-5, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip_norm: 1.0, gamma: 0.8 }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    pub steps: usize,
    #[serde(default = "one_usize")]
    pub batch_size: usize,
    pub val_every: usize,
    pub checkpoint_every: usize,
    #[serde(default = "default_keep")]
    pub keep_last: usize,
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    /// Stop (with a checkpoint) after this many minutes of training.
    pub max_minutes: Option<f64>,
    /// Refuse to start a run whose training step is estimated to need more
    /// GiB than this (default: the memory free on the machine).
    pub max_memory_gib: Option<f64>,
    /// Consecutive non-finite steps that stop the run.
    #[serde(default = "default_max_nonfinite")]
    pub max_nonfinite: usize,
    /// Validate (and keep as `best`) a moving average of the weights,
    /// a ← d·a + (1 − d)·w after every step (0.99–0.999 typical; off when
    /// left out).
    pub ema_decay: Option<f64>,
    /// Data-parallel training: a count (that many devices from the run's
    /// `device` on: `cuda` with 2 is cuda:0 and cuda:1, `flex` with 2 two
    /// replicas of the CPU) or a list of device names, the first of which
    /// must be the run's `device`. Each device takes `batch_size` samples
    /// of every step: the effective batch is devices × batch_size.
    #[serde(default)]
    pub devices: Devices,
}

/// `train.devices`: how many devices, or which.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Devices {
    Count(usize),
    Names(Vec<String>),
}

impl Default for Devices {
    fn default() -> Self {
        Devices::Count(1)
    }
}

/// At most this many devices in `train.devices`.
pub const MAX_DEVICES: usize = 64;

/// The backend of a config that names none.
pub fn default_device() -> String {
    "flex".into()
}
fn default_output() -> PathBuf {
    "runs".into()
}
fn default_train_split() -> String {
    "train".into()
}
fn default_val_split() -> String {
    "val".into()
}
fn default_holdout_every() -> usize {
    20
}
fn default_spread() -> f64 {
    0.55
}
fn default_rig() -> String {
    "orbit".into()
}
fn default_scene_kind() -> String {
    "room".into()
}
fn yes() -> bool {
    true
}
fn one() -> f64 {
    1.0
}
fn one_usize() -> usize {
    1
}
fn default_workers() -> usize {
    2
}
fn default_keep() -> usize {
    3
}
fn default_log_every() -> usize {
    10
}
fn default_max_nonfinite() -> usize {
    20
}

/// The largest lookup radius a config may ask for.
pub const MAX_RADIUS: usize = 16;
/// The largest image side a config may ask for (the memory estimate
/// refuses most sizes well below it).
pub const MAX_SIDE: usize = 8192;

/// A run name is one folder name inside `output_dir`: not empty, no path
/// separator, not `.` or `..`.
pub fn check_run_name(name: &str) -> Result<(), InvalidValue> {
    if name.is_empty() || name == "." || name == ".." || name.contains(['/', '\\', '\0']) {
        return Err(InvalidValue(format!("`{name}` is not a folder name inside output_dir (no `/`, `\\`, `.` or `..`)")));
    }
    Ok(())
}

fn at_least_one(values: &[(&str, usize)]) -> Result<(), InvalidValue> {
    match values.iter().find(|(_, v)| *v == 0) {
        Some((key, _)) => Err(InvalidValue(format!("{key} is 0, expected at least 1"))),
        None => Ok(()),
    }
}

/// A finite value for which `ok` holds.
pub(crate) fn in_range(key: &str, value: f64, ok: impl Fn(f64) -> bool, expected: &str) -> Result<(), InvalidValue> {
    if value.is_finite() && ok(value) {
        Ok(())
    } else {
        Err(InvalidValue(format!("{key} is {value}, expected a finite value {expected}")))
    }
}

impl RunConfig {
    /// Parses and checks a run config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let invalid = ConfigError::invalid(path);
        let err = |message: String| invalid(InvalidValue(message));
        let config: RunConfig = toml::from_str(text).map_err(|source| ConfigError::Parse { path: path.to_path_buf(), source })?;
        config.model.resolve().map_err(&invalid)?;
        let d = &config.data;
        ramdepth_model::model::check_input_size(d.height, d.width).map_err(|source| ConfigError::Model {
            path: path.to_path_buf(),
            key: "data.height/width",
            source,
        })?;
        check_run_name(&config.name).map_err(|e| err(format!("name: {e}")))?;
        config.check_values().map_err(&invalid)?;
        if d.protocol == Protocol::Stereo && (d.kind != DatasetKind::Unreal || d.sources != 1) {
            return Err(err("data.protocol = \"stereo\" needs kind = \"unreal\" and sources = 1".into()));
        }
        if let Some(g) = &d.generate {
            g.kind_and_rig().map_err(&invalid)?;
        }
        ramdepth_runtime::device::DeviceName::parse(&config.device).map_err(|e| err(format!("device: {e}")))?;
        config.device_names().map_err(&invalid)?;
        Ok(config)
    }

    /// The names of the devices the run trains on, the run's `device`
    /// first (`train.devices`).
    pub fn device_names(&self) -> Result<Vec<String>, InvalidValue> {
        use ramdepth_runtime::device::DeviceName;
        let bad = |what: String| InvalidValue(format!("train.devices: {what}"));
        let main = DeviceName::parse(&self.device).map_err(|e| InvalidValue(format!("device: {e}")))?;
        let names = match &self.train.devices {
            Devices::Count(n) => (0..*n).map(|i| main.offset(i)).collect(),
            Devices::Names(names) => {
                for name in names {
                    DeviceName::parse(name).map_err(|e| bad(e.to_string()))?;
                }
                match names.first() {
                    Some(first) if *first != self.device => {
                        return Err(bad(format!("the first device `{first}` must be the run's `device` (`{}`)", self.device)))
                    }
                    _ => names.clone(),
                }
            }
        };
        match names.len() {
            0 => Err(bad("no device, expected at least one".into())),
            n if n > MAX_DEVICES => Err(bad(format!("{n} devices, expected at most {MAX_DEVICES}"))),
            _ => Ok(names),
        }
    }

    /// Samples per training step over every device.
    pub fn effective_batch(&self) -> usize {
        self.train.batch_size * self.device_names().map_or(1, |d| d.len())
    }

    /// Every numeric value within its range, each error naming its key.
    pub fn check_values(&self) -> Result<(), InvalidValue> {
        let (d, o, t) = (&self.data, &self.optim, &self.train);
        at_least_one(&[
            ("data.sources", d.sources),
            ("data.iterations", d.iterations),
            ("data.workers", d.workers),
            ("train.steps", t.steps),
            ("train.batch_size", t.batch_size),
            ("train.val_every", t.val_every),
            ("train.checkpoint_every", t.checkpoint_every),
            ("train.keep_last", t.keep_last),
            ("train.log_every", t.log_every),
            ("train.max_nonfinite", t.max_nonfinite),
        ])?;
        at_least_one(&[("data.val_iterations", d.val_iterations.unwrap_or(1)), ("data.val_samples", d.val_samples.unwrap_or(1))])?;
        if d.holdout_every < 2 {
            return Err(InvalidValue(format!("data.holdout_every is {}, expected at least 2 (one scene in so many held out)", d.holdout_every)));
        }
        in_range("data.crop_scale", d.crop_scale, |x| x >= 1.0, "≥ 1")?;
        in_range("data.color_jitter", d.color_jitter, |x| (0.0..1.0).contains(&x), "0 ≤ x < 1")?;
        in_range("optim.lr", o.lr, |x| x > 0.0, "> 0")?;
        in_range("optim.weight_decay", o.weight_decay, |x| x >= 0.0, "≥ 0")?;
        in_range("optim.beta1", o.beta1, |x| (0.0..1.0).contains(&x), "0 ≤ β₁ < 1")?;
        in_range("optim.beta2", o.beta2, |x| (0.0..1.0).contains(&x), "0 ≤ β₂ < 1")?;
        in_range("optim.eps", o.eps, |x| x > 0.0, "> 0")?;
        in_range("optim.clip_norm", o.clip_norm, |x| x > 0.0, "> 0")?;
        in_range("optim.gamma", o.gamma, |x| x > 0.0 && x <= 1.0, "0 < γ ≤ 1")?;
        if let Some(m) = t.max_minutes {
            in_range("train.max_minutes", m, |x| x > 0.0, "> 0")?;
        }
        if let Some(m) = t.max_memory_gib {
            in_range("train.max_memory_gib", m, |x| x > 0.0, "> 0")?;
        }
        if let Some(e) = t.ema_decay {
            in_range("train.ema_decay", e, |x| x > 0.0 && x < 1.0, "0 < d < 1")?;
        }
        self.schedule.check()?;
        if let Some(r) = self.model.radius {
            if r > MAX_RADIUS {
                return Err(InvalidValue(format!("model.radius is {r}, expected at most {MAX_RADIUS} (a {0}×{0} window per pixel)", 2 * MAX_RADIUS + 1)));
            }
        }
        for (key, v) in [("data.height", d.height), ("data.width", d.width)] {
            if v > MAX_SIDE {
                return Err(InvalidValue(format!("{key} is {v}, expected at most {MAX_SIDE} pixels")));
            }
        }
        if let Some(g) = &d.generate {
            at_least_one(&[("data.generate.scenes", g.scenes)])?;
            if g.views < 2 {
                return Err(InvalidValue(format!("data.generate.views is {}, expected at least 2 (a reference and a source)", g.views)));
            }
            for (key, v) in [("data.generate.height", g.height), ("data.generate.width", g.width)] {
                if !(8..=MAX_SIDE).contains(&v) {
                    return Err(InvalidValue(format!("{key} is {v}, expected 8 to {MAX_SIDE} pixels")));
                }
            }
            in_range("data.generate.spread", g.spread, |x| x > 0.0 && x < std::f64::consts::FRAC_PI_2, "0 < spread < π/2")?;
            for (key, pair) in [("data.generate.scale", g.scale), ("data.generate.stereo_baseline", g.stereo_baseline)] {
                if let Some([a, b]) = pair {
                    if !(a > 0.0 && a <= b && b.is_finite()) {
                        return Err(InvalidValue(format!("{key} is [{a}, {b}], expected 0 < min ≤ max")));
                    }
                }
            }
        }
        Ok(())
    }

    pub fn run_dir(&self) -> PathBuf {
        self.output_dir.join(&self.name)
    }

    /// The (inner, non-autodiff) device at the configured precision.
    pub fn inner_device(&self) -> Result<burn::tensor::Device, TrainError> {
        Ok(ramdepth_runtime::device::device_with_precision(&self.device, self.precision.as_str())?)
    }

    /// Every training device (inner, at the configured precision), the
    /// run's `device` first ([`Self::device_names`]).
    pub fn inner_devices(&self) -> Result<Vec<burn::tensor::Device>, TrainError> {
        let names = self.device_names().map_err(TrainError::Invalid)?;
        names.iter().map(|n| Ok(ramdepth_runtime::device::device_with_precision(n, self.precision.as_str())?)).collect()
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::chain;

    const GOOD: &str = r#"
name = "t"
[model]
preset = "tiny"
[data]
kind = "blendedmvs"
root = "x"
height = 64
width = 96
sources = 2
iterations = 4
[train]
steps = 10
val_every = 5
checkpoint_every = 5
"#;

    #[test]
    fn parses_and_applies_defaults() {
        let c = RunConfig::from_toml(GOOD, Path::new("good.toml")).unwrap();
        assert_eq!(c.optim.lr, 1e-4);
        assert_eq!(c.device, "flex");
        assert!(c.model.resolve().unwrap().deformable);
        assert_eq!((c.device_names().unwrap(), c.effective_batch()), (vec!["flex".to_string()], 1));
    }

    /// `train.devices` as a count or a list, and what is refused, by key.
    #[test]
    fn devices_are_a_count_or_a_list() {
        let with = |device: &str, devices: &str| {
            let text = GOOD
                .replace("name = \"t\"", &format!("name = \"t\"\ndevice = \"{device}\""))
                .replace("checkpoint_every = 5", &format!("checkpoint_every = 5\nbatch_size = 2\ndevices = {devices}"));
            RunConfig::from_toml(&text, Path::new("d.toml"))
        };
        let names = |c: RunConfig| (c.device_names().unwrap(), c.effective_batch());
        let strings = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(names(with("flex", "2").unwrap()), (strings(&["flex", "flex"]), 4));
        assert_eq!(names(with("cuda", "3").unwrap()), (strings(&["cuda", "cuda:1", "cuda:2"]), 6));
        assert_eq!(names(with("cuda:2", "2").unwrap()), (strings(&["cuda:2", "cuda:3"]), 4));
        assert_eq!(names(with("cuda:0", r#"["cuda:0", "cuda:3"]"#).unwrap()), (strings(&["cuda:0", "cuda:3"]), 4));
        for (device, devices, expected) in [
            ("flex", "0", "train.devices: no device"),
            ("flex", "[]", "train.devices: no device"),
            ("flex", "100", "at most 64"),
            ("flex", r#"["cuda:0"]"#, "the first device `cuda:0` must be the run's `device` (`flex`)"),
            ("cuda:0", r#"["cuda:0", "cuda:x"]"#, "train.devices: unknown device `cuda:x`"),
            ("flex:1", "1", "device: unknown device `flex:1`"),
        ] {
            let e = chain(&with(device, devices).unwrap_err());
            assert!(e.contains("d.toml") && e.contains(expected), "{device} / {devices}: {e}");
        }
    }

    #[test]
    fn unknown_key_names_the_key_the_file_and_the_line() {
        let bad = GOOD.replace("steps = 10", "stepz = 10");
        let e = chain(&RunConfig::from_toml(&bad, Path::new("bad.toml")).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("stepz") && e.contains("line"), "{e}");
    }

    #[test]
    fn optim_keys_left_out_take_the_papers_values() {
        let c = RunConfig::from_toml(&format!("{GOOD}[optim]\nlr = 5e-4\n"), Path::new("o.toml")).unwrap();
        assert_eq!((c.optim.lr, c.optim.weight_decay, c.optim.clip_norm, c.optim.gamma), (5e-4, 1e-5, 1.0, 0.8));
        let e = chain(&RunConfig::from_toml(&format!("{GOOD}[optim]\nlr = 5e-4\nbeta = 0.9\n"), Path::new("o.toml")).unwrap_err());
        assert!(e.contains("beta") && e.contains("o.toml"), "{e}");
    }

    #[test]
    fn stereo_protocol_needs_unreal_and_one_source() {
        let stereo = GOOD.replace("iterations = 4", "iterations = 4\nprotocol = \"stereo\"");
        let e = RunConfig::from_toml(&stereo, Path::new("s.toml")).unwrap_err().to_string();
        assert!(e.contains("s.toml") && e.contains("unreal"), "{e}");
        let two = stereo.replace("blendedmvs", "unreal");
        assert!(RunConfig::from_toml(&two, Path::new("s.toml")).unwrap_err().to_string().contains("sources = 1"));
        let ok = RunConfig::from_toml(&two.replace("sources = 2", "sources = 1"), Path::new("s.toml")).unwrap();
        assert_eq!(ok.data.protocol, Protocol::Stereo);
    }

    #[test]
    fn generate_scene_and_rig_typos_name_the_key() {
        let with = |extra: &str| format!("{GOOD}\n[data.generate]\nscenes = 2\nviews = 3\nheight = 64\nwidth = 96\n{extra}");
        let ok = RunConfig::from_toml(&with("scene = \"ground-boxes\"\nrig = \"ground-ring\""), Path::new("g.toml")).unwrap();
        assert_eq!(ok.data.generate.unwrap().kind_and_rig().unwrap(), (ramdepth_synth::SceneKind::GroundBoxes, ramdepth_synth::Rig::GroundRing));
        let e = RunConfig::from_toml(&with("rig = \"ground-rign\""), Path::new("g.toml")).unwrap_err().to_string();
        assert!(e.contains("g.toml") && e.contains("data.generate.rig") && e.contains("ground-rign"), "{e}");
        let e = RunConfig::from_toml(&with("scene = \"grund-boxes\""), Path::new("g.toml")).unwrap_err().to_string();
        assert!(e.contains("data.generate.scene"), "{e}");
        let e = RunConfig::from_toml(&with("scale = [2.0, 1.0]"), Path::new("g.toml")).unwrap_err().to_string();
        assert!(e.contains("g.toml") && e.contains("data.generate.scale"), "{e}");
        assert_eq!(RunConfig::from_toml(&with("scale = [1.0, 1.0]"), Path::new("g.toml")).unwrap().data.generate.unwrap().scale, Some([1.0, 1.0]));
        // The ring stands on the ground of a ground-boxes scene.
        let e = RunConfig::from_toml(&with("rig = \"ground-ring\""), Path::new("g.toml")).unwrap_err().to_string();
        assert!(e.contains("ground-boxes"), "{e}");
        let e = RunConfig::from_toml(&with("rig = \"ground-track\""), Path::new("g.toml")).unwrap_err().to_string();
        assert!(e.contains("ground-track") && e.contains("ground-boxes"), "{e}");
    }

    #[test]
    fn augmentation_keys_reach_the_training_pipeline_only() {
        let c = RunConfig::from_toml(&GOOD.replace("iterations = 4", "iterations = 4\nflip = true\ncolor_jitter = 0.3"), Path::new("a.toml")).unwrap();
        let train = crate::data::pipeline(&c.data, true);
        assert!(train.flip && train.color_jitter == Some(ramdepth_data::ColorJitter::new(0.3)));
        let val = crate::data::pipeline(&c.data, false);
        assert!(!val.flip && val.color_jitter.is_none());
        let e = RunConfig::from_toml(&GOOD.replace("iterations = 4", "iterations = 4\ncolor_jitter = 1.5"), Path::new("a.toml")).unwrap_err().to_string();
        assert!(e.contains("a.toml") && e.contains("data.color_jitter"), "{e}");
    }

    #[test]
    fn ema_decay_must_lie_between_0_and_1() {
        let with = |d: &str| RunConfig::from_toml(&GOOD.replace("steps = 10", &format!("steps = 10\nema_decay = {d}")), Path::new("e.toml"));
        assert_eq!(with("0.99").unwrap().train.ema_decay, Some(0.99));
        let e = with("1.0").unwrap_err().to_string();
        assert!(e.contains("e.toml") && e.contains("train.ema_decay"), "{e}");
        assert!(RunConfig::from_toml(GOOD, Path::new("e.toml")).unwrap().train.ema_decay.is_none());
    }

    /// Each value that would panic (a remainder by zero, an assertion) or
    /// train nonsense is refused, the message naming the file and the key.
    #[test]
    fn out_of_range_values_name_their_key() {
        let cases: &[(&str, &str, &str)] = &[
            ("val_every = 5", "val_every = 0", "train.val_every"),
            ("checkpoint_every = 5", "checkpoint_every = 0", "train.checkpoint_every"),
            ("steps = 10", "steps = 10\nlog_every = 0", "train.log_every"),
            ("steps = 10", "steps = 10\nkeep_last = 0", "train.keep_last"),
            ("steps = 10", "steps = 10\nmax_nonfinite = 0", "train.max_nonfinite"),
            ("steps = 10", "steps = 10\nmax_minutes = -1.0", "train.max_minutes"),
            ("steps = 10", "steps = 10\nmax_memory_gib = 0.0", "train.max_memory_gib"),
            ("iterations = 4", "iterations = 4\nval_iterations = 0", "data.val_iterations"),
            ("iterations = 4", "iterations = 4\nworkers = 0", "data.workers"),
            ("iterations = 4", "iterations = 4\ncrop_scale = nan", "data.crop_scale"),
            ("sources = 2", "sources = 0", "data.sources"),
            ("height = 64", "height = 100000", "data.height"),
            ("preset = \"tiny\"", "preset = \"tiny\"\nradius = 1000", "model.radius"),
            ("name = \"t\"", "name = \"../x\"", "name: `../x`"),
        ];
        for (from, to, key) in cases {
            let e = RunConfig::from_toml(&GOOD.replace(from, to), Path::new("r.toml")).unwrap_err().to_string();
            assert!(e.contains("r.toml") && e.contains(key), "{to}: {e}");
        }
        let optim: &[(&str, &str)] = &[
            ("lr = -1e-4", "optim.lr"),
            ("lr = nan", "optim.lr"),
            ("beta1 = 2.0", "optim.beta1"),
            ("beta2 = 1.0", "optim.beta2"),
            ("clip_norm = -1.0", "optim.clip_norm"),
            ("eps = 0.0", "optim.eps"),
            ("weight_decay = inf", "optim.weight_decay"),
            ("gamma = 0.0", "optim.gamma"),
        ];
        for (line, key) in optim {
            let e = RunConfig::from_toml(&format!("{GOOD}[optim]\n{line}\n"), Path::new("r.toml")).unwrap_err().to_string();
            assert!(e.contains("r.toml") && e.contains(key), "{line}: {e}");
        }
        let e = RunConfig::from_toml(&format!("{GOOD}[schedule]\nkind = \"step\"\nmilestones = [5]\nfactor = -0.1\n"), Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("schedule.factor"), "{e}");
        let generate = |extra: &str| format!("{GOOD}\n[data.generate]\nscenes = 2\nviews = 3\nheight = 64\nwidth = 96\n{extra}");
        for (extra, key) in [("spread = -0.5", "data.generate.spread"), ("stereo_baseline = [0.0, 1.0]", "data.generate.stereo_baseline")] {
            let e = RunConfig::from_toml(&generate(extra), Path::new("r.toml")).unwrap_err().to_string();
            assert!(e.contains(key), "{extra}: {e}");
        }
        let e = RunConfig::from_toml(&generate("").replace("views = 3", "views = 0"), Path::new("r.toml")).unwrap_err().to_string();
        assert!(e.contains("data.generate.views"), "{e}");
    }

    /// `window = "image"` is the preset's own setting (so its checkpoints
    /// match those from before the option); `epipolar` is recorded; the
    /// spacing needs the epipolar window; a typo names the key.
    #[test]
    fn the_window_resolves_into_the_model_config() {
        use ramdepth_model::window::Window;
        let with = |lines: &str| RunConfig::from_toml(&GOOD.replace("preset = \"tiny\"", &format!("preset = \"tiny\"\n{lines}")), Path::new("w.toml"));
        assert_eq!(with("window = \"image\"").unwrap().model.resolve().unwrap(), RamDepthConfig::tiny());
        let epipolar = with("window = \"epipolar\"\nepipolar_step = 0.1").unwrap().model.resolve().unwrap();
        assert_eq!((epipolar.window, epipolar.epipolar_step), (Some(Window::Epipolar), Some(0.1)));
        let e = with("epipolar_step = 0.1").unwrap_err().to_string();
        assert!(e.contains("model.epipolar_step"), "{e}");
        let e = chain(&with("window = \"epipolr\"").unwrap_err());
        assert!(e.contains("window") && e.contains("w.toml"), "{e}");
    }

    #[test]
    fn wrong_type_is_an_error() {
        let bad = GOOD.replace("sources = 2", "sources = \"two\"");
        let e = chain(&RunConfig::from_toml(&bad, Path::new("bad.toml")).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("sources"), "{e}");
    }

    #[test]
    fn size_not_multiple_of_8_is_refused() {
        let bad = GOOD.replace("height = 64", "height = 60");
        assert!(RunConfig::from_toml(&bad, Path::new("b.toml")).is_err());
    }
}

#[cfg(test)]
mod shipped {
    use super::*;

    /// Every config in `configs/` parses and checks out.
    #[test]
    fn shipped_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                RunConfig::from_file(&path).unwrap_or_else(|e| panic!("{}", crate::error::chain(&e)));
                n += 1;
            }
        }
        assert!(n >= 4, "expected the shipped configs in {}", dir.display());
    }
}
