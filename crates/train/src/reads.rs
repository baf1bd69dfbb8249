//! Reads from the device back to the host, counted. On a GPU each read
//! waits for every queued kernel to finish, so the training loop makes as
//! few as it can: one a step, the loss and the squared gradient norm
//! together, which the guard against non-finite steps needs before it
//! lets the optimiser step (a skipped step must not reach the weights or
//! AdamW's moments). The count is per thread, the thread that runs the
//! loop, and is logged with each step (`reads` in `metrics.jsonl`). The
//! forward itself reads nothing in training: its geometry comes from the
//! loader's host copies of the cameras (`ramdepth_model::Views::cameras`).

use std::cell::Cell;

use burn::tensor::Tensor;

thread_local! {
    static READS: Cell<usize> = const { Cell::new(0) };
}

/// The values of `tensor` on the host, as f32: one read.
pub fn values<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    READS.with(|r| r.set(r.get() + 1));
    tensor.try_to_vec_as::<f32>().expect("f32 values")
}

/// Reads made on this thread through [`values`] so far.
pub fn count() -> usize {
    READS.with(Cell::get)
}
