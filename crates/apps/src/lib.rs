//! What a trained RAMDepth is used for: a dataset's evaluation protocol
//! (`eval`), depth for posed photos (`predict`), keyframe ranking and the
//! view-pruning experiment (`rank`), and weights in and out of other formats
//! (`interchange`).

pub mod error;
pub mod eval;
pub mod interchange;
pub mod predict;
pub mod rank;

pub use error::AppError;
