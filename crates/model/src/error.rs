//! Errors of the model crate that are not about weight files
//! ([`crate::WeightsError`]): a path that cannot run, and input sizes.

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ModelError {
    #[error("the {path} path cannot run on {device} in {dtype}")]
    PathUnavailable { path: String, device: String, dtype: String },
    #[error("image size {width}×{height} is not a positive multiple of {multiple}")]
    InputSize { width: usize, height: usize, multiple: usize },
}
