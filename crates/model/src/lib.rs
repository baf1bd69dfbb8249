//! The RAMDepth network (Conti et al., 3DV 2024) as burn modules, following
//! the model contract (`docs/model.md`). The model knows nothing of file
//! formats beyond its own weights, nor of datasets.
//!
//! One file per concept of the paper: [`encoder`], [`geometry`],
//! [`correlation`], [`offsets`], [`update`], [`upsample`], and the loop in
//! [`model`]; beside them the config, the weights' names ([`weights`]) and
//! the precision policy ([`precision`]). The modules take their operations
//! from [`ops`], the one seam to the CPU kernels of `ramdepth-kernels`,
//! chosen once per forward: the seam knows no module, and each module
//! hands the kernels its weights in their terms where they need them.
//! Where the network runs (devices, replicas, memory budgets) is
//! `ramdepth-runtime`'s concern, not this crate's.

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
pub use model::{rank_sources, Cameras, Prediction, RamDepth, Upsampling, Views};
pub use ops::{Ops, Path};
pub use weights::{load_safetensors, save_safetensors, WeightsError};
