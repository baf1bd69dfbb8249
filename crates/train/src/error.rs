//! Errors of the training layer. Each names the file (and key) at fault; an
//! error from below (I/O, TOML, JSON, the data and model crates, burn's
//! records) is kept as the source, not repeated in the message, so that a
//! report of the whole chain reads each cause once.

use std::path::{Path, PathBuf};

use burn::store::burn_pack;
use burn::store::RecordError;
use ramdepth_data::DataError;
use ramdepth_model::ModelError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file or folder that could not be read, written, created or removed.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done: "reading", "writing", "creating", …
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A checkpoint's JSON (its model config or train state).
    #[error("parsing {}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: no such checkpoint", path.display())]
    NoCheckpoint { path: PathBuf },
    /// A checkpoint whose files are not those its manifest lists
    /// ([`crate::checkpoint::damage`] says why).
    #[error("{}: damaged checkpoint ({why})", path.display())]
    DamagedCheckpoint { path: PathBuf, why: String },
    /// An optimizer record (burnpack) whose tensors do not read.
    #[error("{}: damaged checkpoint (its optimizer state does not read)", path.display())]
    DamagedOptimizerRecord {
        path: PathBuf,
        #[source]
        source: burn_pack::Error,
    },
    /// An optimizer record with a tensor that names no parameter (its
    /// manifest lost), which burn would panic on while loading it.
    #[error("{}: damaged checkpoint (optimizer state `{name}` names no parameter)", path.display())]
    UnnamedOptimizerState { path: PathBuf, name: String },
    #[error("{}: checkpoint of another model: {difference}", path.display())]
    ConfigMismatch { path: PathBuf, difference: ConfigDifference },
    /// A model record (burnpack) that could not be saved or loaded.
    #[error("{action} the model record {}", path.display())]
    ModelRecord {
        /// "saving" or "loading".
        action: &'static str,
        path: PathBuf,
        #[source]
        source: burn_pack::Error,
    },
    /// The optimizer state of a checkpoint that could not be saved or loaded.
    #[error("{action} the optimizer state {}", path.display())]
    OptimizerRecord {
        /// "saving" or "loading".
        action: &'static str,
        path: PathBuf,
        #[source]
        source: RecordError,
    },
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Runtime(#[from] ramdepth_runtime::RuntimeError),
    #[error("data.val_split = \"holdout\": holding out every {every}th of the {scenes} scene(s) of split `{split}` leaves one side empty")]
    Holdout { split: String, scenes: usize, every: usize },
    #[error(
        "data.val_split = \"{split}\" shares {} scene(s) with the evaluation protocol's split `{protocol}` ({}{}): the best checkpoint would be chosen on the scenes it is evaluated on. Use val_split = \"holdout\", or set data.validate_on_eval_scenes = true",
        shared.len(), shared.iter().take(3).cloned().collect::<Vec<_>>().join(", "), if shared.len() > 3 { ", …" } else { "" }
    )]
    ValidationOnEvalScenes { split: String, protocol: &'static str, shared: Vec<String> },
    #[error("{}: dataset root does not exist", root.display())]
    NoDatasetRoot { root: PathBuf },
    #[error("{}: the training split has no sample", root.display())]
    EmptySplit { root: PathBuf },
    #[error("{}: fewer samples than one batch of {batch_size}", root.display())]
    SmallerThanBatch { root: PathBuf, batch_size: usize },
    #[error("the loader ended before step {step}")]
    LoaderEnded { step: usize },
    /// Foreign sources (`data.val_foreign`, `foreign_sources`) of another size.
    #[error("{sample}: foreign sources from {donor} are {}×{}, the sample {}×{}", donor_size.0, donor_size.1, sample_size.0, sample_size.1)]
    ForeignSize { sample: String, donor: String, donor_size: (usize, usize), sample_size: (usize, usize) },
    /// Foreign sources asked for (by the named setting) where every sample
    /// shows the same scene.
    #[error("{setting} needs samples of at least two scenes")]
    OneScene { setting: &'static str },
    #[error("the ndarray backend has no backward for bilinear interpolation, which `convex_upsampling = false` trains through: use flex or wgpu")]
    NoBilinearBackward,
    #[error("--resume: no checkpoint in {}", dir.display())]
    NothingToResume { dir: PathBuf },
    #[error("--resume: no intact checkpoint in {} (damaged ones moved to {}/)", dir.display(), crate::checkpoint::QUARANTINE)]
    NoIntactCheckpoint { dir: PathBuf, set_aside: Vec<PathBuf> },
    #[error("run name: {0}")]
    RunName(InvalidValue),
    #[error("{0}")]
    Invalid(InvalidValue),
    #[error("the replica on device {rank} of train.devices failed: {message}")]
    Replica { rank: usize, message: String },
    #[error("a batch of {items} items does not split evenly over {devices} devices")]
    UnevenShares { items: usize, devices: usize },
    #[error("{shares} shares of a batch for {devices} devices: a batch source must give one share per device")]
    SharesMismatch { shares: usize, devices: usize },
    #[error("{} is in use by another training run (process {holder}); wait for it to end, or choose another run name", run_dir.display())]
    RunLocked { run_dir: PathBuf, holder: String },
    #[error("{} already holds checkpoints ({}): pass --resume to continue, or choose another run name", run_dir.display(), checkpoint.display())]
    RunExists { run_dir: PathBuf, checkpoint: PathBuf },
    #[error(
        "stopped after {count} consecutive non-finite steps (last good checkpoint: {})",
        last_checkpoint.as_deref().map_or("none".into(), Path::to_string_lossy)
    )]
    NonFinite { count: usize, last_checkpoint: Option<PathBuf> },
    /// A stop asked for through [`crate::stop::StopRequest`]: the run
    /// stopped at `step`, and `checkpoint` is where it resumes (none when
    /// no step was trained).
    #[error(
        "stopped on request at step {step} ({})",
        checkpoint.as_deref().map_or("no step trained, nothing to save".into(), |c| format!("checkpoint {}", c.display()))
    )]
    Stopped { step: usize, checkpoint: Option<PathBuf> },
}

impl TrainError {
    /// Turns an I/O error on `path` into [`TrainError::Io`].
    pub fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Self + 'a {
        move |source| Self::Io { action, path: path.to_path_buf(), source }
    }
}

/// The first field of the model config in which a checkpoint (or a
/// weights file's recorded config) differs from the run's.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("model.{key} is {checkpoint} in the checkpoint but {config} in the config")]
pub struct ConfigDifference {
    /// The field of `RamDepthConfig`.
    pub key: String,
    /// Its value in the checkpoint.
    pub checkpoint: serde_json::Value,
    /// Its value in the config.
    pub config: serde_json::Value,
}

/// Errors of a TOML config (a run or an evaluation description), naming the
/// file and, where it is about one value, the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Not TOML, an unknown key or a wrong type (the source names line and key).
    #[error("parsing {}", path.display())]
    Parse {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    /// A value that parses but cannot work.
    #[error("{}: {problem}", path.display())]
    Invalid { path: PathBuf, problem: InvalidValue },
    /// A value the model refuses (`data.height/width` not a multiple of 8).
    #[error("{}: {key}", path.display())]
    Model {
        path: PathBuf,
        key: &'static str,
        #[source]
        source: ModelError,
    },
}

impl ConfigError {
    /// Turns what is wrong with a value of the config at `path` into
    /// [`ConfigError::Invalid`].
    pub fn invalid(path: &Path) -> impl Fn(InvalidValue) -> Self + '_ {
        move |problem| Self::Invalid { path: path.to_path_buf(), problem }
    }
}

/// What is wrong with one value of a config, its key named
/// (`model.preset: unknown preset …`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct InvalidValue(pub String);

/// An error and its causes, each once, as one line.
pub fn one_line(error: &dyn std::error::Error) -> String {
    let mut out = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        out += &format!(": {e}");
        cause = e.source();
    }
    out
}

/// [`one_line`], under the name the tests use.
#[cfg(test)]
pub(crate) fn chain(error: &dyn std::error::Error) -> String {
    one_line(error)
}
