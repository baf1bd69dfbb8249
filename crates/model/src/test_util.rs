//! Helpers shared by the model's unit tests.

use burn::tensor::Tensor;

/// Relative L2 error of `a` against `b`.
pub(crate) fn relative_l2<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    let norm = b.clone().powf_scalar(2.0).sum().sqrt().into_scalar::<f32>();
    (a - b).powf_scalar(2.0).sum().sqrt().into_scalar::<f32>() / norm.max(1e-12)
}

/// False (and a note) where oneDNN does not load and the run does not
/// require it; a failure where it is required.
pub(crate) fn onednn_loaded() -> bool {
    use ramdepth_kernels::onednn;
    if onednn::available() {
        return true;
    }
    let required = std::env::var("RAMDEPTH_REQUIRE_ONEDNN").is_ok_and(|v| v == "1");
    assert!(!required, "RAMDEPTH_REQUIRE_ONEDNN=1 but: {}", onednn::status());
    eprintln!("skipped: {}", onednn::status());
    false
}

/// Affine parameters and running statistics of `bn` drawn far from their
/// initial values (γ ≈ 1 ± 0.5, β ≈ ±1, mean ≈ 0.5 ± 1, var in 0.1–1.1),
/// so that a folding or normalisation bug shows.
pub(crate) fn randomise_batch_norm(bn: &mut crate::batch_norm::BatchNorm2d) {
    use burn::module::{Param, RunningState};
    use burn::tensor::Distribution;
    let (c, device) = (bn.weight.dims()[0], bn.weight.device());
    let random = |mean, std| Tensor::<1>::random([c], Distribution::Normal(mean, std), &device);
    bn.weight = Param::from_tensor(random(1.0, 0.5));
    bn.bias = Param::from_tensor(random(0.0, 1.0));
    bn.running_mean = RunningState::new(random(0.5, 1.0));
    bn.running_var = RunningState::new(random(0.0, 0.5).abs().add_scalar(0.1));
}
