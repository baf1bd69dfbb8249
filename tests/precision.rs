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
    cfg.precision = ramdepth_train::config::Precision::Bf16;
    let device = cfg.inner_device().unwrap();
    assert_eq!(device.settings().float_dtype, FloatDType::BF16);
    assert_eq!(ramdepth_model::RamDepthConfig::tiny().init(&device).update.head1.weight.val().dtype(), DType::BF16);

    let report = train_quietly(&cfg, StartOptions::default());
    let losses = logged_losses(&report.run_dir);
    assert_eq!(report.skipped_steps, 0, "bf16 steps went non-finite");
    let (first, last) = (losses[..5].iter().sum::<f64>() / 5.0, losses[losses.len() - 5..].iter().sum::<f64>() / 5.0);
    assert!(last < 0.8 * first, "bf16 loss did not fall: {first:.3} → {last:.3}");

    // The geometry stays in f32: at 160×128 the 1/8 grid has 320 cells, past
    // the 256 up to which bf16 holds integers, yet the prediction agrees
    // with the same weights run in f32 (on ndarray) to bf16's precision.
    let ckpt = report.run_dir.join("checkpoints").join(ramdepth_train::checkpoint::step_name(40));
    let f32_device = ramdepth_model::device_by_name("ndarray").unwrap();
    let (half, _) = ramdepth_apps::interchange::load_model(&ckpt, None, &device).unwrap();
    // ndarray has no bf16: hand it the weights converted to f32.
    let mut full = ramdepth_model::RamDepthConfig::tiny().init(&f32_device);
    let weights = ramdepth_tests::safetensors_f32(&ramdepth_tests::state_dict(&half));
    ramdepth_model::weights::load_safetensors_bytes(&mut full, weights, "bf16 weights as f32").unwrap();
    assert_eq!(full.update.head1.weight.val().dtype(), DType::F32);
    let views = ramdepth_tests::random_views(2, 128, 160, &f32_device);
    let on = |t: &burn::tensor::Tensor<5>| burn::tensor::Tensor::<5>::from_data(t.to_data(), &device);
    let on4 = |t: &burn::tensor::Tensor<4>| burn::tensor::Tensor::<4>::from_data(t.to_data(), &device);
    let half_views =
        ramdepth_model::Views { reference: on4(&views.reference), sources: on(&views.sources), intrinsics: on4(&views.intrinsics), poses: on4(&views.poses) };
    let a = ramdepth_tests::host(&half.infer(&half_views, 4).depth());
    let b = ramdepth_tests::host(&full.infer(&views, 4).depth());
    let err = ramdepth_tests::relative_l2(&a, &b);
    assert!(err < 0.03, "bf16 inference differs from f32 by {err:.4} (relative L2)");

    // Once used, the device keeps its precision: asking for another is refused.
    let e = ramdepth_model::device::device_with_precision("flex", "f32").unwrap_err().to_string();
    assert!(e.contains("before anything runs"), "{e}");
    assert!(ramdepth_model::device::device_with_precision("flex", "f64").unwrap_err().to_string().contains("unknown precision"));
}
