//! The RAMDepth network (Conti et al., 3DV 2024) as burn modules, following
//! the model contract (`docs/model.md`). The model knows nothing of file
//! formats beyond its own weights, nor of datasets.
//!
//! One file per concept of the paper: [`encoder`], [`geometry`],
//! [`correlation`], [`offsets`], [`update`], [`upsample`], and the loop in
//! [`model`]. The modules take their operations from [`ops`], the one seam
//! to the CPU kernels of `ramdepth-kernels`, chosen once per forward.

pub mod batch_norm;
pub mod config;
pub mod correlation;
pub mod encoder;
pub mod error;
pub mod geometry;
pub mod layers;
pub mod model;
pub mod normalization;
pub mod offsets;
pub mod ops;
#[cfg(test)]
mod path_tests;
pub mod precision;
#[cfg(test)]
mod test_util;
pub mod update;
pub mod upsample;
pub mod weights;
pub mod window;

pub use config::RamDepthConfig;
pub use error::ModelError;
pub use model::{rank_sources, Prediction, RamDepth, Upsampling, Views};
pub use ops::{Ops, Path};
pub use weights::{load_safetensors, save_safetensors, WeightsError};
