//! Fast paths of RAMDepth's operations on burn's flex CPU backend, apart
//! from the paper's modules (crate `ramdepth-model`), which reach them
//! through one seam (`ramdepth_model::ops`). This crate depends on burn
//! alone: it takes tensors and plain f32 weights, never the model's types,
//! and it decides nothing about when it runs: each function says which
//! device, precision and mode (inference or training) it is for, and the
//! caller chooses.
//!
//! - [`onednn`]: oneDNN's convolutions, loaded at run time where installed;
//!   [`onednn_conv`] runs burn convolutions on it, with autodiff.
//! - [`shifted_conv`], [`shifted_conv_grad`]: stride-1 convolutions as
//!   accumulated GEMMs over shifted views, for inference and training.
//! - [`channels_last`]: the refinement step and the encoder of inference
//!   with their maps channels-last, in buffers reused across iterations.
//! - [`lookup`], [`lookup_grad`]: the correlation lookup as one loop, and
//!   as a training operation with its own backward.
//! - [`gru_grad`], [`convex_grad`], [`batch_norm_grad`]: training
//!   operations (the ConvGRU's element-wise steps, the convex upsampling,
//!   BatchNorm) with their own backward passes; [`elementwise`]: one-pass
//!   inference steps.

pub mod batch_norm_grad;
pub mod channels_last;
pub mod convex_grad;
pub mod elementwise;
pub mod flex;
pub mod gru_grad;
pub mod lookup;
pub mod lookup_grad;
pub mod onednn;
pub mod onednn_conv;
pub mod shifted_conv;
pub mod shifted_conv_grad;
#[cfg(test)]
mod test_util;

pub use onednn::Activation;
