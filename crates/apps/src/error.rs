//! Errors of the applications. Each names the file (and key, sample or
//! image) at fault; an error from below is kept as the source, not repeated
//! in the message.

use std::path::{Path, PathBuf};

use burn::store::{burn_pack, SafetensorsStoreError};
use ramdepth_data::DataError;
use ramdepth_model::WeightsError;
use ramdepth_train::error::{ConfigError, TrainError};

use crate::interchange::CONFIG_KEY;

#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// Configs, checkpoints, data feeding: what the training layer reports.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// An evaluation config.
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] ramdepth_model::ModelError),
    #[error(transparent)]
    Runtime(#[from] ramdepth_runtime::RuntimeError),
    /// A weights file whose keys or shapes are not the model's.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// A file or folder that could not be read, written or created.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done: "reading", "writing", "creating", …
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: no such checkpoint or weights file", path.display())]
    NoWeights { path: PathBuf },
    #[error("{}: a folder but not a checkpoint (no model.bpk inside)", path.display())]
    NotACheckpoint { path: PathBuf },
    #[error("{}: unknown weights extension `.{extension}` (expected a checkpoint folder, .safetensors, .bpk or .pth)", path.display())]
    UnknownWeightsFormat { path: PathBuf, extension: String },
    #[error("{}: not a safetensors file", path.display())]
    NotSafetensors {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error("{}: not a burnpack file", path.display())]
    NotBurnpack {
        path: PathBuf,
        #[source]
        source: burn_pack::Error,
    },
    #[error("{}: metadata `{CONFIG_KEY}`", path.display())]
    RecordedConfig {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: the file records no model config: name one (`--model tiny|paper` or a [model] section)", path.display())]
    NoRecordedConfig { path: PathBuf },
    #[error("{}: no RAMDepth state dict found (tried the top level and the keys state_dict, model_state_dict, model)", path.display())]
    NoStateDict { path: PathBuf },
    #[error("loading {}", path.display())]
    LoadBurnpack {
        path: PathBuf,
        #[source]
        source: burn_pack::Error,
    },
    #[error("{}: the export target must end in .safetensors (the burnpack record is written beside it)", path.display())]
    ExportTarget { path: PathBuf },
    #[error("writing {}", path.display())]
    SaveSafetensors {
        path: PathBuf,
        #[source]
        source: SafetensorsStoreError,
    },
    #[error("writing {}", path.display())]
    SaveBurnpack {
        path: PathBuf,
        #[source]
        source: burn_pack::Error,
    },

    #[error("the model has no device")]
    NoDevice,
    #[error("the evaluation split has no sample")]
    NoSamples,
    #[error("sample {index} ({id})")]
    Sample {
        index: usize,
        id: String,
        #[source]
        source: DataError,
    },
    #[error("predict needs at least one source per reference")]
    NoSources,
    #[error("{}: no view named `{name}`", model.display())]
    UnknownImage { model: PathBuf, name: String },
    #[error("{name}: no usable source (no other view overlaps it)")]
    NoUsableSource { name: String },
    #[error("{}: no reference has a usable source", model.display())]
    NoReference { model: PathBuf },
    #[error("view pruning needs samples with at least 2 sources (found {found})")]
    TooFewSources { found: usize },
}

impl AppError {
    /// Turns an I/O error on `path` into [`AppError::Io`].
    pub fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Self + 'a {
        move |source| Self::Io { action, path: path.to_path_buf(), source }
    }
}

/// An error and its causes, each once, as one line: what a test looks for.
#[cfg(test)]
pub(crate) fn chain(error: &dyn std::error::Error) -> String {
    let mut out = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        out += &format!(": {e}");
        cause = e.source();
    }
    out
}
