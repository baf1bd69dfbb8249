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
    /// computes in it. burn 0.22 has no autocast, so this is the precision
    /// of everything, weights and AdamW state included.
    #[serde(default = "default_precision")]
    pub precision: String,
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

/// A preset plus overrides of its fields.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `paper` or `tiny`.
    pub preset: String,
    pub deformable: Option<bool>,
    pub convex_upsampling: Option<bool>,
    pub radius: Option<usize>,
    /// The depth head's bias at initialisation (see `RamDepthConfig::initial_step`).
    pub initial_step: Option<f64>,
}

impl ModelSection {
    pub fn resolve(&self) -> Result<RamDepthConfig, InvalidValue> {
        let mut c = RamDepthConfig::preset(&self.preset)
            .ok_or_else(|| InvalidValue(format!("model.preset: unknown preset `{}` (expected `paper` or `tiny`)", self.preset)))?;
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
    /// Also validate with each sample's source images swapped for another
    /// scene's (cameras kept): only a gap between the two errors shows the
    /// model matches views rather than guessing from the reference alone.
    #[serde(default)]
    pub val_foreign: bool,
    /// UnrealStereo4K: `stereo` trains on the frame's other camera as the
    /// one source (`sources` must then be 1).
    #[serde(default)]
    pub protocol: Protocol,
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
}

impl GenerateSection {
    /// The scene kind and rig, or an error naming the key.
    pub fn kind_and_rig(&self) -> Result<(ramdepth_data::SceneKind, ramdepth_data::Rig), InvalidValue> {
        let kind = self.scene.parse().map_err(|e: String| InvalidValue(format!("data.generate.scene: {e}")))?;
        let rig: ramdepth_data::Rig = self.rig.parse().map_err(|e: String| InvalidValue(format!("data.generate.rig: {e}")))?;
        if rig.needs_ground() && kind != ramdepth_data::SceneKind::GroundBoxes {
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
    /// Consecutive non-finite steps that stop the run.
    #[serde(default = "default_max_nonfinite")]
    pub max_nonfinite: usize,
    /// Validate (and keep as `best`) a moving average of the weights,
    /// a ← d·a + (1 − d)·w after every step (0.99–0.999 typical; off when
    /// left out).
    pub ema_decay: Option<f64>,
}

/// The backend of a config that names none.
pub fn default_device() -> String {
    "flex".into()
}
fn default_precision() -> String {
    "f32".into()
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
        if d.sources == 0 || d.iterations == 0 {
            return Err(err("data.sources and data.iterations must be at least 1".into()));
        }
        if d.protocol == Protocol::Stereo && (d.kind != DatasetKind::Unreal || d.sources != 1) {
            return Err(err("data.protocol = \"stereo\" needs kind = \"unreal\" and sources = 1".into()));
        }
        if let Some(g) = &d.generate {
            g.kind_and_rig().map_err(&invalid)?;
            if let Some([a, b]) = g.scale {
                if !(a > 0.0 && a <= b && b.is_finite()) {
                    return Err(err(format!("data.generate.scale is [{a}, {b}], expected 0 < min ≤ max")));
                }
            }
        }
        if config.train.steps == 0 || config.train.batch_size == 0 {
            return Err(err("train.steps and train.batch_size must be at least 1".into()));
        }
        if d.crop_scale < 1.0 {
            return Err(err(format!("data.crop_scale is {}, expected ≥ 1", d.crop_scale)));
        }
        if let Some(e) = config.train.ema_decay {
            if !(e > 0.0 && e < 1.0) {
                return Err(err(format!("train.ema_decay is {e}, expected 0 < d < 1")));
            }
        }
        if !(0.0..1.0).contains(&d.color_jitter) {
            return Err(err(format!("data.color_jitter is {}, expected 0 ≤ x < 1", d.color_jitter)));
        }
        if !ramdepth_model::device::DEVICE_NAMES.contains(&config.device.as_str()) {
            return Err(err(format!("device: unknown device `{}` (expected one of {:?})", config.device, ramdepth_model::device::DEVICE_NAMES)));
        }
        if !ramdepth_model::device::PRECISIONS.contains(&config.precision.as_str()) {
            return Err(err(format!("precision: unknown precision `{}` (expected one of {:?})", config.precision, ramdepth_model::device::PRECISIONS)));
        }
        Ok(config)
    }

    pub fn run_dir(&self) -> PathBuf {
        self.output_dir.join(&self.name)
    }

    /// The (inner, non-autodiff) device at the configured precision.
    pub fn inner_device(&self) -> Result<burn::tensor::Device, TrainError> {
        Ok(ramdepth_model::device::device_with_precision(&self.device, &self.precision)?)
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
        assert_eq!(ok.data.generate.unwrap().kind_and_rig().unwrap(), (ramdepth_data::SceneKind::GroundBoxes, ramdepth_data::Rig::GroundRing));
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
