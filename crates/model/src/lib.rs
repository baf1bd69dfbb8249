//! The RAMDepth network (Conti et al., 3DV 2024) as burn modules, following
//! `shared/SPEC.md`. The model knows nothing of files formats beyond its own
//! weights, nor of datasets.

pub mod batch_norm;
pub mod batch_norm_grad;
mod channels_last;
pub mod config;
pub mod convex_grad;
pub mod correlation;
pub mod device;
pub mod encoder;
pub mod error;
pub mod flops;
pub mod geometry;
pub mod gru_grad;
pub mod layers;
pub mod lookup_grad;
pub mod model;
pub mod normalization;
pub mod shifted_conv;
pub mod shifted_conv_grad;
#[cfg(test)]
mod test_util;
pub mod offsets;
pub mod onednn;
pub mod onednn_conv;
pub mod update;
pub mod upsample;
pub mod weights;

pub use config::RamDepthConfig;
pub use device::{device_by_name, join_cpu_pool};
pub use error::ModelError;
pub use model::{rank_sources, Prediction, RamDepth, Upsampling, Views};
pub use weights::{load_safetensors, save_safetensors, WeightsError};
