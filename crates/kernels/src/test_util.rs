//! Helpers shared by the kernels' unit tests.

use burn::tensor::Tensor;

/// Relative L2 error of `a` against `b`.
pub(crate) fn relative_l2<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    let norm = b.clone().powf_scalar(2.0).sum().sqrt().into_scalar::<f32>();
    (a - b).powf_scalar(2.0).sum().sqrt().into_scalar::<f32>() / norm.max(1e-12)
}

/// False (and a note) where oneDNN does not load and the run does not
/// require it; a failure where it is required (`RAMDEPTH_REQUIRE_ONEDNN=1`,
/// set by `.ci/run`, which installs it).
pub(crate) fn onednn_loaded() -> bool {
    if crate::onednn::available() {
        return true;
    }
    let required = std::env::var("RAMDEPTH_REQUIRE_ONEDNN").is_ok_and(|v| v == "1");
    assert!(!required, "RAMDEPTH_REQUIRE_ONEDNN=1 but: {}", crate::onednn::status());
    eprintln!("skipped: {}", crate::onednn::status());
    false
}
