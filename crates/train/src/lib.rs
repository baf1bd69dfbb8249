//! Training of RAMDepth: joins the model and the data layers.

pub mod grads;
pub mod loss;

pub use loss::sequence_loss;
pub mod bench;
