//! Reduced precision (`precision = "bf16"`): the device's default float
//! type, so weights, activations and optimizer state all use it. In a test
//! binary of its own because a device's precision is set once per process.

use burn::tensor::{DType, FloatDType};
use ramdepth_tests::{logged_losses, train_quietly, training_config};
use ramdepth_train::trainer::StartOptions;

#[test]
fn bf16_training_runs_in_bf16_and_learns() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = training_config(dir.path(), &dir.path().join("data"), "bf16", 40, 40);
    cfg.precision = "bf16".into();
    let device = cfg.inner_device().unwrap();
    assert_eq!(device.settings().float_dtype, FloatDType::BF16);
    assert_eq!(ramdepth_model::RamDepthConfig::tiny().init(&device).update.head1.weight.val().dtype(), DType::BF16);

    let report = train_quietly(&cfg, StartOptions::default());
    let losses = logged_losses(&report.run_dir);
    assert_eq!(report.skipped_steps, 0, "bf16 steps went non-finite");
    let (first, last) = (losses[..5].iter().sum::<f64>() / 5.0, losses[losses.len() - 5..].iter().sum::<f64>() / 5.0);
    assert!(last < 0.8 * first, "bf16 loss did not fall: {first:.3} → {last:.3}");

    // Once used, the device keeps its precision: asking for another is refused.
    let e = ramdepth_model::device::device_with_precision("flex", "f32").unwrap_err();
    assert!(e.contains("before anything runs"), "{e}");
    assert!(ramdepth_model::device::device_with_precision("flex", "f64").unwrap_err().contains("unknown precision"));
}
