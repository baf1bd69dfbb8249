//! Errors of the training layer; each names the file (and key) at fault.

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Config { path: String, message: String },
    #[error("{path}: checkpoint of another model: {message}")]
    ConfigMismatch { path: String, message: String },
    #[error("{0}")]
    Data(String),
    #[error("{0}")]
    Weights(#[from] ramdepth_model::WeightsError),
    #[error("stopped after {count} consecutive non-finite steps (last good checkpoint: {last_checkpoint})")]
    NonFinite { count: usize, last_checkpoint: String },
    #[error("{0}")]
    Other(String),
}
