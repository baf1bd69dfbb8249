//! `ramdepth eval`: a dataset's evaluation protocol (sources, cycles,
//! units) over a split, metrics per image averaged over images, reported
//! overall and per scene as a table, JSON and CSV.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use indicatif::{ProgressBar, ProgressStyle};
use ramdepth_data::datasets::DVMVS_KEYFRAME_DISTANCE;
use ramdepth_data::error::write_bytes;
use ramdepth_data::{Fit, MultiViewDataset, Pipeline, SourceRule};
use ramdepth_model::RamDepth;
use serde::{Deserialize, Serialize};

pub use ramdepth_train::config::Protocol;
use ramdepth_train::config::{default_device, DatasetKind, GenerateSection, ModelSection};
use ramdepth_train::data::{self, DatasetSpec};
use ramdepth_train::error::{ConfigError, InvalidValue, TrainError};
use ramdepth_train::metrics::{
    image_metrics, oracle_constant_metrics, oracle_constant_relative_metrics, relative_metrics, relative_table, table, DepthMetrics, MetricsMean,
    RelativeDepthMetrics, RelativeMean,
};

use crate::error::AppError;

/// The TOML of `ramdepth eval --config` (see `configs/eval/`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Results go to `output_dir/name`.
    pub name: String,
    #[serde(default = "default_device")]
    pub device: String,
    #[serde(default = "default_output")]
    pub output_dir: PathBuf,
    /// The model, for weights that do not record their config (`.pth`);
    /// checked against the checkpoint's config otherwise.
    pub model: Option<ModelSection>,
    pub data: EvalData,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalData {
    pub kind: DatasetKind,
    pub root: PathBuf,
    #[serde(default = "default_split")]
    pub split: String,
    /// Sources per reference (4 in the paper; stereo always uses 1).
    #[serde(default = "four")]
    pub sources: usize,
    /// Refinement iterations; default 10 cycles over the sources (40 for stereo).
    pub iterations: Option<usize>,
    /// Resize to this size first; without it the native size is used,
    /// cropped to a multiple of 8.
    pub height: Option<usize>,
    pub width: Option<usize>,
    /// Must match the training setting of the checkpoint.
    #[serde(default = "yes")]
    pub normalize_poses: bool,
    /// Evaluate only the first N samples of the split.
    pub max_samples: Option<usize>,
    #[serde(default)]
    pub protocol: Protocol,
    /// UnrealStereo4K video: target the successor of each listed frame, as
    /// RAMDepth's code does.
    #[serde(default)]
    pub successor: bool,
    /// UnrealStereo4K: read RAMDepth's quarter-resolution PNG copy.
    #[serde(default)]
    pub quarter_png: bool,
    /// DTU: ground truth from `Depths_raw` (full resolution).
    #[serde(default)]
    pub dtu_raw_depth: bool,
    /// A control: replace each sample's source images with another scene's
    /// (cameras kept). A model that matches views does much worse so; one
    /// that guesses from the reference alone does not.
    #[serde(default)]
    pub foreign_sources: bool,
    /// Posed photos: how each reference's sources are chosen, `overlap`
    /// (the default: the best views by pose overlap, earlier or later) or
    /// `keyframes` (the most recent previous frames that pass DeepVideoMVS's
    /// keyframe test, [`ramdepth_data::datasets::keyframe_sources`]).
    #[serde(default)]
    pub sources_rule: SourcesRule,
    /// The keyframe test's combined pose distance (translation in the
    /// dataset's units plus rotation); DeepVideoMVS's 0.1 by default.
    pub keyframe_distance: Option<f64>,
    /// Which metrics: `depth` (MAE, RMSE, fractions above thresholds) or
    /// `mvd` (those and the multi-view depth benchmarks' relative errors,
    /// unscaled and median-scaled). `mvd` by default for posed photos,
    /// `depth` otherwise.
    pub metrics: Option<MetricsSet>,
    /// Generate a synthetic dataset at `root` first if it does not exist.
    pub generate: Option<GenerateSection>,
}

/// The key `data.sources_rule`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourcesRule {
    #[default]
    Overlap,
    Keyframes,
}

/// The key `data.metrics`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MetricsSet {
    /// MAE, RMSE, relative MAE and the fractions above thresholds.
    Depth,
    /// [`MetricsSet::Depth`] and [`RelativeDepthMetrics`] (Robust MVD Benchmark).
    Mvd,
}

fn default_output() -> PathBuf {
    "runs/eval".into()
}
fn default_split() -> String {
    "test".into()
}
fn four() -> usize {
    4
}
fn yes() -> bool {
    true
}

impl EvalConfig {
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let invalid = ConfigError::invalid(path);
        let err = |message: String| invalid(InvalidValue(message));
        let config: EvalConfig = toml::from_str(text).map_err(|source| ConfigError::Parse { path: path.to_path_buf(), source })?;
        if let Some(m) = &config.model {
            m.resolve().map_err(&invalid)?;
        }
        let d = &config.data;
        match (d.height, d.width) {
            (Some(h), Some(w)) => ramdepth_model::model::check_input_size(h, w).map_err(|source| ConfigError::Model {
                path: path.to_path_buf(),
                key: "data.height/width",
                source,
            })?,
            (None, None) => {}
            _ => return Err(err("data.height and data.width go together".into())),
        }
        if d.sources == 0 || d.iterations == Some(0) {
            return Err(err("data.sources and data.iterations must be at least 1".into()));
        }
        if let Some(g) = &d.generate {
            g.kind_and_rig().map_err(&invalid)?;
        }
        if d.protocol == Protocol::Stereo && d.kind != DatasetKind::Unreal {
            return Err(err("data.protocol = \"stereo\" exists for UnrealStereo4K only".into()));
        }
        if d.sources_rule == SourcesRule::Keyframes && d.kind != DatasetKind::Posed {
            return Err(err("data.sources_rule = \"keyframes\" exists for posed photos (data.kind = \"posed\") only".into()));
        }
        if let Some(k) = d.keyframe_distance {
            if d.sources_rule != SourcesRule::Keyframes {
                return Err(err("data.keyframe_distance goes with data.sources_rule = \"keyframes\"".into()));
            }
            if !(k.is_finite() && k >= 0.0) {
                return Err(err(format!("data.keyframe_distance must be a finite distance ≥ 0, not {k}")));
            }
        }
        if !ramdepth_runtime::device::DEVICE_NAMES.contains(&config.device.as_str()) {
            return Err(err(format!("device: unknown device `{}` (expected one of {:?})", config.device, ramdepth_runtime::device::DEVICE_NAMES)));
        }
        Ok(config)
    }

    pub fn run_dir(&self) -> PathBuf {
        self.output_dir.join(&self.name)
    }

    /// Sources actually used: one for stereo.
    pub fn sources(&self) -> usize {
        if self.data.protocol == Protocol::Stereo {
            1
        } else {
            self.data.sources
        }
    }

    /// The paper's default: 10 cycles over the sources, 40 for stereo.
    pub fn iterations(&self) -> usize {
        self.data.iterations.unwrap_or(if self.data.protocol == Protocol::Stereo { 40 } else { 10 * self.sources() })
    }

    /// The unit the metrics are in.
    pub fn unit(&self) -> &'static str {
        match (self.data.kind, self.data.protocol) {
            (DatasetKind::Unreal, Protocol::Stereo) => "disparity px",
            (DatasetKind::Dtu, _) => "mm",
            (DatasetKind::Blendedmvs, _) => "scene units",
            _ => "m",
        }
    }

    /// How sources are chosen (overlap unless `sources_rule = "keyframes"`).
    pub fn source_rule(&self) -> SourceRule {
        match self.data.sources_rule {
            SourcesRule::Overlap => SourceRule::Overlap,
            SourcesRule::Keyframes => SourceRule::Keyframes { distance: self.data.keyframe_distance.unwrap_or(DVMVS_KEYFRAME_DISTANCE) },
        }
    }

    /// The metrics reported: `data.metrics`, else `mvd` for posed photos.
    pub fn metrics(&self) -> MetricsSet {
        self.data.metrics.unwrap_or(if self.data.kind == DatasetKind::Posed { MetricsSet::Mvd } else { MetricsSet::Depth })
    }

    /// How the sources are chosen, in words: the posed photos' rule, else the
    /// dataset's own protocol.
    pub fn sources_description(&self) -> String {
        if self.data.kind == DatasetKind::Posed {
            self.source_rule().to_string()
        } else {
            "the dataset's protocol".into()
        }
    }

    pub fn spec(&self) -> DatasetSpec {
        let d = &self.data;
        DatasetSpec {
            source_rule: self.source_rule(),
            stereo: d.protocol == Protocol::Stereo,
            successor: d.successor,
            quarter_png: d.quarter_png,
            dtu_raw_depth: d.dtu_raw_depth,
            ..DatasetSpec::new(d.kind, d.root.clone(), &d.split, self.sources())
        }
    }

    /// Resize if asked, crop to a multiple of 8, normalise poses if asked.
    pub fn pipeline(&self) -> Pipeline {
        Pipeline {
            resize: self.data.width.zip(self.data.height),
            fit_multiple: Some((8, Fit::Crop)),
            normalise_poses: self.data.normalize_poses,
            ..Pipeline::default()
        }
    }

    /// Opens the split (generating synthetic data first if configured).
    pub fn open(&self) -> Result<std::sync::Arc<dyn MultiViewDataset>, TrainError> {
        data::ensure_generated_at(self.data.kind, &self.data.root, self.data.generate.as_ref(), self.data.quarter_png)?;
        if !self.data.root.exists() {
            return Err(TrainError::NoDatasetRoot { root: self.data.root.clone() });
        }
        data::open_spec(&self.spec())
    }
}

/// One evaluated image; `metrics` is `None` when it has no valid pixel.
#[derive(Clone, Debug, Serialize)]
pub struct ImageResult {
    pub id: String,
    pub scene: String,
    pub metrics: Option<DepthMetrics>,
    /// The image predicted as its own true median (a reference, see
    /// [`ramdepth_train::metrics::oracle_constant_metrics`]).
    pub oracle_constant: Option<DepthMetrics>,
    /// The multi-view depth benchmarks' metrics (`metrics = "mvd"`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relative: Option<RelativeDepthMetrics>,
    /// The same of the oracle constant.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relative_oracle_constant: Option<RelativeDepthMetrics>,
}

/// Means of [`RelativeDepthMetrics`] over the images (`metrics = "mvd"`).
#[derive(Clone, Debug, Serialize)]
pub struct RelativeReport {
    pub overall: Option<RelativeDepthMetrics>,
    pub oracle_constant: Option<RelativeDepthMetrics>,
    pub scenes: BTreeMap<String, Option<RelativeDepthMetrics>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub name: String,
    pub checkpoint: String,
    pub unit: String,
    pub iterations: usize,
    pub sources: usize,
    /// How the sources were chosen ([`EvalConfig::sources_description`]).
    pub sources_rule: String,
    /// Source images from another scene (the control).
    pub foreign_sources: bool,
    pub metrics: MetricsSet,
    /// Mean over images with at least one valid pixel; `None` if there is none.
    pub overall: Option<DepthMetrics>,
    /// Every image predicted as its own true median depth: a reference for
    /// `overall` (a model near it has learnt little beyond the scale).
    pub oracle_constant: Option<DepthMetrics>,
    pub scenes: BTreeMap<String, Option<DepthMetrics>>,
    /// Images left out for having no valid pixel.
    pub images_without_valid_pixels: usize,
    /// What the dataset left out of the split, and why (references with too
    /// few sources by the rule among them), in words.
    pub left_out: String,
    /// The multi-view depth benchmarks' metrics (`metrics = "mvd"`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relative: Option<RelativeReport>,
    pub images: Vec<ImageResult>,
    pub seconds: f64,
}

/// What [`evaluate`] needs besides the model and the data.
#[derive(Clone, Debug)]
pub struct EvalSettings {
    pub iterations: usize,
    pub pipeline: Pipeline,
    /// Convert prediction and ground truth to disparity pixels (stereo).
    pub stereo: bool,
    pub max_samples: Option<usize>,
    /// Source images from another scene (see [`EvalData::foreign_sources`]).
    pub foreign_sources: bool,
    /// Also measure [`RelativeDepthMetrics`].
    pub relative: bool,
    pub quiet: bool,
    /// Where each image's result goes as it is finished, one JSON line
    /// ([`IMAGES_LOG`]), so that an evaluation stopped part way keeps the
    /// images it measured. The file is started anew.
    pub images_log: Option<PathBuf>,
}

/// The per-image log an evaluation writes into its run folder.
pub const IMAGES_LOG: &str = "images.jsonl";

/// Appends one whole line per call: a line is written by one `write`, which
/// a signal does not split, so a stopped run leaves only whole lines.
struct LineLog {
    path: PathBuf,
    file: std::fs::File,
}

impl LineLog {
    fn create(path: &Path) -> Result<Self, AppError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(AppError::io("creating", dir))?;
        }
        let file = std::fs::File::create(path).map_err(AppError::io("creating", path))?;
        Ok(Self { path: path.to_path_buf(), file })
    }

    fn append(&mut self, value: &impl Serialize) -> Result<(), AppError> {
        use std::io::Write;
        let mut line = serde_json::to_string(value).expect("a result serialises");
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(AppError::io("writing", &self.path))
    }
}

/// Runs `model` (in inference mode) over `dataset` and measures it.
pub fn evaluate(model: &RamDepth, dataset: &dyn MultiViewDataset, settings: &EvalSettings) -> Result<(Vec<ImageResult>, f64), AppError> {
    let device = model.devices().first().cloned().ok_or(AppError::NoDevice)?;
    let count = settings.max_samples.map_or(dataset.len(), |n| n.min(dataset.len()));
    if count == 0 {
        return Err(AppError::NoSamples);
    }
    let bar = if settings.quiet { ProgressBar::hidden() } else { ProgressBar::new(count as u64) };
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]").expect("template"));
    let start = std::time::Instant::now();
    let mut results = Vec::with_capacity(count);
    let mut running = MetricsMean::default();
    let mut log = settings.images_log.as_deref().map(LineLog::create).transpose()?;
    for i in 0..count {
        let load = |index: usize| dataset.sample(index).map_err(|source| AppError::Sample { index, id: dataset.sample_id(index).to_string(), source });
        let mut sample = load(i)?;
        if settings.foreign_sources {
            let j = data::donor_index(dataset, i).ok_or(TrainError::OneScene { setting: "foreign_sources" })?;
            sample = data::with_foreign_sources(&sample, &load(j)?)?;
        }
        let p = data::prepare_sample(sample, &settings.pipeline, i, &device)?;
        let depth = model.infer(&p.views, settings.iterations).depth();
        let mut pred: Vec<f32> = depth.try_to_vec_as::<f32>().expect("f32 depth").iter().map(|d| d * p.scale).collect();
        let mut gt = p.gt;
        if settings.stereo {
            let fx = p.sample.intrinsics[0][0][0];
            let baseline = p.sample.poses()[0][0][3].abs() * p.sample.scale;
            pred = depth_to_disparity(&pred, fx, baseline);
            gt = depth_to_disparity(&gt, fx, baseline);
        }
        let metrics = image_metrics(&pred, &gt);
        let oracle_constant = oracle_constant_metrics(&gt);
        let relative = settings.relative.then(|| relative_metrics(&pred, &gt)).flatten();
        let relative_oracle_constant = settings.relative.then(|| oracle_constant_relative_metrics(&gt)).flatten();
        if let Some(m) = &metrics {
            running.add(m);
        }
        if let Some(m) = running.mean() {
            bar.set_message(format!("MAE {:.4} RMSE {:.4}", m.mae, m.rmse));
        }
        let result =
            ImageResult { id: p.sample.id.to_string(), scene: p.sample.id.scene.clone(), metrics, oracle_constant, relative, relative_oracle_constant };
        if let Some(log) = &mut log {
            log.append(&result)?;
        }
        results.push(result);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((results, start.elapsed().as_secs_f64()))
}

/// Stereo protocol: depth → disparity in pixels, fx·baseline / max(d, 0.1)
/// for d > 0 (0 elsewhere, which stays invalid).
pub fn depth_to_disparity(depth: &[f32], fx: f64, baseline: f64) -> Vec<f32> {
    depth.iter().map(|&d| if d > 0.0 { (fx * baseline / (d as f64).max(0.1)) as f32 } else { 0.0 }).collect()
}

/// Overall and per-scene means of per-image results.
pub fn summarise(images: &[ImageResult]) -> (Option<DepthMetrics>, BTreeMap<String, Option<DepthMetrics>>) {
    let mut overall = MetricsMean::default();
    let mut scenes: BTreeMap<String, MetricsMean> = BTreeMap::new();
    for r in images {
        let scene = scenes.entry(r.scene.clone()).or_default();
        if let Some(m) = &r.metrics {
            overall.add(m);
            scene.add(m);
        }
    }
    (overall.mean(), scenes.into_iter().map(|(k, v)| (k, v.mean())).collect())
}

/// Overall, oracle-constant and per-scene means of the images'
/// [`RelativeDepthMetrics`].
pub fn summarise_relative(images: &[ImageResult]) -> RelativeReport {
    let mut scenes: BTreeMap<String, RelativeMean> = BTreeMap::new();
    for r in images {
        let scene = scenes.entry(r.scene.clone()).or_default();
        if let Some(m) = &r.relative {
            scene.add(m);
        }
    }
    RelativeReport {
        overall: RelativeMean::over(images.iter().filter_map(|r| r.relative.as_ref())),
        oracle_constant: RelativeMean::over(images.iter().filter_map(|r| r.relative_oracle_constant.as_ref())),
        scenes: scenes.into_iter().map(|(k, v)| (k, v.mean())).collect(),
    }
}

/// Evaluates as `config` says and writes `metrics.json` and `metrics.csv`
/// into its run folder, and each image's row into [`IMAGES_LOG`] as soon
/// as it is measured.
pub fn run_eval(config: &EvalConfig, model: &RamDepth, checkpoint: &Path, quiet: bool) -> Result<EvalReport, AppError> {
    let dataset = config.open()?;
    let settings = EvalSettings {
        iterations: config.iterations(),
        pipeline: config.pipeline(),
        stereo: config.data.protocol == Protocol::Stereo,
        max_samples: config.data.max_samples,
        foreign_sources: config.data.foreign_sources,
        relative: config.metrics() == MetricsSet::Mvd,
        quiet,
        images_log: Some(config.run_dir().join(IMAGES_LOG)),
    };
    let (images, seconds) = evaluate(&model.valid(), &*dataset, &settings)?;
    let (overall, scenes) = summarise(&images);
    let report = EvalReport {
        name: config.name.clone(),
        checkpoint: checkpoint.display().to_string(),
        unit: config.unit().into(),
        iterations: settings.iterations,
        sources: config.sources(),
        sources_rule: config.sources_description(),
        foreign_sources: config.data.foreign_sources,
        metrics: config.metrics(),
        overall,
        oracle_constant: MetricsMean::over(images.iter().filter_map(|r| r.oracle_constant.as_ref())),
        scenes,
        images_without_valid_pixels: images.iter().filter(|r| r.metrics.is_none()).count(),
        left_out: dataset.drop_report().to_string(),
        relative: settings.relative.then(|| summarise_relative(&images)),
        images,
        seconds,
    };
    write_report(&report, &config.run_dir())?;
    Ok(report)
}

/// `metrics.json` (everything) and `metrics.csv` (one row per image, scene
/// and the overall mean; empty cells where no pixel was valid; with
/// `metrics = "mvd"` the [`RelativeDepthMetrics`] columns follow,
/// [`RELATIVE_CSV_COLUMNS`]).
pub fn write_report(report: &EvalReport, dir: &Path) -> Result<(), AppError> {
    std::fs::create_dir_all(dir).map_err(AppError::io("creating", dir))?;
    // Each file whole or not at all, a stopped run included.
    write_bytes(&dir.join("metrics.json"), serde_json::to_string_pretty(report).expect("report serialises").as_bytes())?;
    let relative = report.relative.as_ref();
    let mut csv = String::from("level,name,scene,images,pixels,mae,rmse,rel_mae,above_1,above_2,above_3,above_4,above_8");
    if relative.is_some() {
        csv += ",";
        csv += RELATIVE_CSV_COLUMNS;
    }
    csv += "\n";
    let mut row = |level: &str, name: &str, scene: &str, m: &Option<DepthMetrics>, r: Option<&Option<RelativeDepthMetrics>>| {
        csv += &format!("{level},{name},{scene},");
        match m {
            Some(m) => {
                csv += &format!("{},{},{},{},{}", m.images, m.pixels, m.mae, m.rmse, m.rel_mae);
                for a in m.above {
                    csv += &format!(",{a}");
                }
            }
            None => csv += "0,0,,,,,,,,",
        }
        match r {
            Some(Some(r)) => {
                for e in [&r.raw, &r.median_scaled] {
                    csv += &format!(",{},{},{},{},{}", e.abs_rel, e.sq_rel, e.rmse, e.delta_1_25, e.inlier_1_03);
                }
                csv += &format!(",{}", r.scale);
            }
            Some(None) => csv += &",".repeat(11),
            None => {}
        }
        csv += "\n";
    };
    let some = |r: &Option<RelativeDepthMetrics>| relative.map(|_| r.clone());
    for r in &report.images {
        row("image", &r.id.replace(',', ";"), &r.scene, &r.metrics, some(&r.relative).as_ref());
    }
    for (scene, m) in &report.scenes {
        let r = relative.map(|rel| rel.scenes.get(scene).cloned().flatten());
        row("scene", scene, scene, m, r.as_ref());
    }
    row("reference", "oracle_constant", "", &report.oracle_constant, relative.map(|r| &r.oracle_constant));
    row("overall", "overall", "", &report.overall, relative.map(|r| &r.overall));
    Ok(write_bytes(&dir.join("metrics.csv"), csv.as_bytes())?)
}

/// The [`RelativeDepthMetrics`] columns of `metrics.csv`: unscaled
/// (`raw_`), median-scaled (`med_`), then the median-scaling factor.
pub const RELATIVE_CSV_COLUMNS: &str = "raw_abs_rel,raw_sq_rel,raw_rmse,raw_delta_1_25,raw_inlier_1_03,\
    med_abs_rel,med_sq_rel,med_rmse,med_delta_1_25,med_inlier_1_03,med_scale";

/// The label of the overall row: says when the sources were another scene's.
fn overall_label(report: &EvalReport) -> String {
    if report.foreign_sources {
        "overall (foreign sources)".into()
    } else {
        "overall".into()
    }
}

/// The table `ramdepth eval` prints: overall, then each scene, then the
/// oracle constant; with `metrics = "mvd"` a second table of the relative
/// metrics in the same rows.
pub fn report_table(report: &EvalReport) -> String {
    const ORACLE: &str = "oracle constant (each image's true median)";
    let mut rows = vec![(overall_label(report), report.overall.clone())];
    rows.extend(report.scenes.iter().map(|(k, v)| (k.clone(), v.clone())));
    rows.push((ORACLE.into(), report.oracle_constant.clone()));
    let mut out = table(&rows);
    if let Some(r) = &report.relative {
        let mut rows = vec![(overall_label(report), r.overall.clone())];
        rows.extend(r.scenes.iter().map(|(k, v)| (k.clone(), v.clone())));
        rows.push((ORACLE.into(), r.oracle_constant.clone()));
        out += "\nmulti-view depth benchmark metrics (Robust MVD), unscaled and median-scaled (med.):\n\n";
        out += &relative_table(&rows);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::chain;

    const GOOD: &str = r#"
name = "e"
[data]
kind = "unreal"
root = "x"
protocol = "stereo"
"#;

    #[test]
    fn protocol_defaults() {
        let c = EvalConfig::from_toml(GOOD, Path::new("e.toml")).unwrap();
        assert_eq!((c.sources(), c.iterations(), c.unit()), (1, 40, "disparity px"));
        let video = EvalConfig::from_toml(&GOOD.replace("protocol = \"stereo\"", ""), Path::new("e.toml")).unwrap();
        assert_eq!((video.sources(), video.iterations(), video.unit()), (4, 40, "m"));
        let dtu = EvalConfig::from_toml(&GOOD.replace("unreal", "dtu").replace("protocol = \"stereo\"", "sources = 3"), Path::new("e.toml")).unwrap();
        assert_eq!((dtu.sources(), dtu.iterations(), dtu.unit()), (3, 30, "mm"));
    }

    #[test]
    fn bad_keys_are_named() {
        let e = chain(&EvalConfig::from_toml(&GOOD.replace("protocol", "protocl"), Path::new("e.toml")).unwrap_err());
        assert!(e.contains("e.toml") && e.contains("protocl"), "{e}");
        let e = EvalConfig::from_toml(&GOOD.replace("unreal", "dtu"), Path::new("e.toml")).unwrap_err().to_string();
        assert!(e.contains("stereo"), "{e}");
    }

    #[test]
    fn posed_photos_take_a_sources_rule_and_default_to_mvd_metrics() {
        let posed = GOOD.replace("unreal", "posed").replace("protocol = \"stereo\"", "");
        let c = EvalConfig::from_toml(&posed, Path::new("e.toml")).unwrap();
        assert_eq!((c.source_rule(), c.metrics()), (SourceRule::Overlap, MetricsSet::Mvd));
        assert_eq!(c.sources_description(), "overlap");
        let k = EvalConfig::from_toml(&format!("{posed}sources_rule = \"keyframes\"\n"), Path::new("e.toml")).unwrap();
        assert_eq!(k.source_rule(), SourceRule::Keyframes { distance: DVMVS_KEYFRAME_DISTANCE });
        assert_eq!(k.spec().source_rule, k.source_rule());
        assert!(k.sources_description().starts_with("keyframes"), "{}", k.sources_description());
        let k = EvalConfig::from_toml(&format!("{posed}sources_rule = \"keyframes\"\nkeyframe_distance = 0.25\nmetrics = \"depth\"\n"), Path::new("e.toml"))
            .unwrap();
        assert_eq!((k.source_rule(), k.metrics()), (SourceRule::Keyframes { distance: 0.25 }, MetricsSet::Depth));
        let unreal = EvalConfig::from_toml(&GOOD.replace("protocol = \"stereo\"", "metrics = \"mvd\""), Path::new("e.toml")).unwrap();
        assert_eq!((unreal.metrics(), unreal.sources_description().as_str()), (MetricsSet::Mvd, "the dataset's protocol"));
        assert_eq!(EvalConfig::from_toml(GOOD, Path::new("e.toml")).unwrap().metrics(), MetricsSet::Depth);
        // Refused, naming the key.
        for (extra, key) in [
            ("sources_rule = \"nearest\"", "sources_rule"),
            ("metrics = \"kitti\"", "metrics"),
            ("keyframe_distance = 0.2", "keyframe_distance"),
            ("sources_rule = \"keyframes\"\nkeyframe_distance = -1.0", "keyframe_distance"),
        ] {
            let e = chain(&EvalConfig::from_toml(&format!("{posed}{extra}\n"), Path::new("e.toml")).unwrap_err());
            assert!(e.contains(key) && e.contains("e.toml"), "{extra}: {e}");
        }
        let e = chain(&EvalConfig::from_toml(&GOOD.replace("protocol = \"stereo\"", "sources_rule = \"keyframes\""), Path::new("e.toml")).unwrap_err());
        assert!(e.contains("sources_rule") && e.contains("posed"), "{e}");
    }

    #[test]
    fn csv_and_table_carry_the_relative_metrics() {
        let dir = tempfile::tempdir().unwrap();
        let gt = [1.0, 2.0, 4.0];
        let image = |id: &str, scene: &str, pred: &[f32]| ImageResult {
            id: id.into(),
            scene: scene.into(),
            metrics: image_metrics(pred, &gt),
            oracle_constant: oracle_constant_metrics(&gt),
            relative: relative_metrics(pred, &gt),
            relative_oracle_constant: oracle_constant_relative_metrics(&gt),
        };
        let images = vec![image("a0", "a", &[2.0, 4.0, 8.0]), image("b0", "b", &[1.0, 2.0, 4.0])];
        let (overall, scenes) = summarise(&images);
        let relative = summarise_relative(&images);
        assert!((relative.overall.as_ref().unwrap().raw.abs_rel - 0.5).abs() < 1e-12);
        assert_eq!(relative.overall.as_ref().unwrap().median_scaled.abs_rel, 0.0);
        let report = EvalReport {
            name: "t".into(),
            checkpoint: "c".into(),
            unit: "m".into(),
            iterations: 1,
            sources: 1,
            sources_rule: "keyframes".into(),
            foreign_sources: true,
            metrics: MetricsSet::Mvd,
            overall,
            oracle_constant: MetricsMean::over(images.iter().filter_map(|r| r.oracle_constant.as_ref())),
            scenes,
            images_without_valid_pixels: 0,
            left_out: "nothing dropped".into(),
            relative: Some(relative),
            images,
            seconds: 0.0,
        };
        write_report(&report, dir.path()).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
        let header = csv.lines().next().unwrap();
        assert!(header.ends_with(RELATIVE_CSV_COLUMNS), "{header}");
        let width = header.split(',').count();
        assert!(csv.lines().all(|l| l.split(',').count() == width), "{csv}");
        let overall_row = csv.lines().last().unwrap();
        assert!(overall_row.starts_with("overall,overall,,2,6,") && overall_row.contains(",0.5,"), "{overall_row}");
        let table = report_table(&report);
        assert!(table.contains("overall (foreign sources)") && table.contains("Robust MVD") && table.contains("| a | 1 |"), "{table}");
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
        assert_eq!((json["metrics"].as_str(), json["sources_rule"].as_str()), (Some("mvd"), Some("keyframes")));
        assert!(json["relative"]["oracle_constant"]["median_scaled"]["delta_1_25"].is_number());
        assert!(json["images"][0]["relative"]["raw"]["abs_rel"].is_number());
    }

    #[test]
    fn stereo_disparity_conversion() {
        let d = depth_to_disparity(&[2.0, 0.05, 0.0], 100.0, 0.5);
        assert_eq!(d, vec![25.0, 500.0, 0.0]);
    }

    #[test]
    fn summary_skips_images_without_valid_pixels() {
        let m = |mae| Some(DepthMetrics { mae, rmse: mae, images: 1, pixels: 1, ..Default::default() });
        let images = vec![
            ImageResult { id: "a0".into(), scene: "a".into(), metrics: m(1.0), oracle_constant: None, relative: None, relative_oracle_constant: None },
            ImageResult { id: "a1".into(), scene: "a".into(), metrics: None, oracle_constant: None, relative: None, relative_oracle_constant: None },
            ImageResult { id: "b0".into(), scene: "b".into(), metrics: m(3.0), oracle_constant: None, relative: None, relative_oracle_constant: None },
            ImageResult { id: "c0".into(), scene: "c".into(), metrics: None, oracle_constant: None, relative: None, relative_oracle_constant: None },
        ];
        let (overall, scenes) = summarise(&images);
        let overall = overall.unwrap();
        assert_eq!((overall.mae, overall.images), (2.0, 2));
        assert_eq!(scenes["a"].as_ref().unwrap().mae, 1.0);
        assert!(scenes["c"].is_none(), "a scene with no valid pixel has no number");
        let (none, _) = summarise(&images[1..2]);
        assert!(none.is_none());
    }

    #[test]
    fn csv_leaves_empty_cells_for_no_pixels() {
        let dir = tempfile::tempdir().unwrap();
        let images =
            vec![ImageResult { id: "x".into(), scene: "s".into(), metrics: None, oracle_constant: None, relative: None, relative_oracle_constant: None }];
        let (overall, scenes) = summarise(&images);
        let report = EvalReport {
            name: "t".into(),
            checkpoint: "c".into(),
            unit: "m".into(),
            iterations: 1,
            sources: 1,
            sources_rule: "overlap".into(),
            foreign_sources: false,
            metrics: MetricsSet::Depth,
            overall,
            oracle_constant: None,
            scenes,
            images_without_valid_pixels: 1,
            left_out: "nothing dropped".into(),
            relative: None,
            images,
            seconds: 0.0,
        };
        write_report(&report, dir.path()).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
        let last = csv.lines().last().unwrap();
        assert_eq!(last, "overall,overall,,0,0,,,,,,,,");
        assert!(!csv.contains("NaN"));
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
        assert!(json["overall"].is_null());
    }
}

#[cfg(test)]
mod shipped {
    use super::*;

    /// Every config in `configs/eval/` parses and checks out.
    #[test]
    fn shipped_eval_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/eval");
        let mut kinds = std::collections::BTreeSet::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let c = EvalConfig::from_file(&path).unwrap_or_else(|e| panic!("{}", crate::error::chain(&e)));
                kinds.insert(format!("{:?}", c.data.kind));
            }
        }
        assert_eq!(kinds.len(), 5, "one eval config per dataset kind at least (the four datasets and posed photos): {kinds:?}");
    }
}
