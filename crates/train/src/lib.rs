//! Training of RAMDepth: joins the model and the data layers.

pub mod checkpoint;
pub mod clip;
pub mod config;
pub mod data;
pub mod ema;
pub mod error;
pub mod grads;
pub mod loss;
pub mod metrics;
pub mod plot;
pub mod progress;
pub mod reads;
pub mod replicas;
pub mod schedule;
pub mod stop;
pub mod trainer;

pub use loss::{sequence_loss, SequenceLoss};

pub use error::TrainError;
