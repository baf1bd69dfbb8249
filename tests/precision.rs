//! Reduced precision (`precision = "bf16"`): the device's default float
//! type, which the activations use; the weights, their gradients and the
//! optimizer state stay f32 (master weights). In a test binary of its own
//! because a device's precision is set once per process.

use burn::tensor::{DType, FloatDType};
use ramdepth_tests::{flat_parameters, logged_losses, train_quietly, training_config};
use ramdepth_train::trainer::StartOptions;

/// One rayon thread for the whole binary, whichever test comes first, and
/// one test at a time: the resumed run must round as the uninterrupted one
/// does, and flex's parallel reductions split their sums by work stealing.
fn one_thread() -> std::sync::MutexGuard<'static, ()> {
    static ONCE: std::sync::Once = std::sync::Once::new();
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONCE.call_once(|| rayon::ThreadPoolBuilder::new().num_threads(1).build_global().expect("the first use of rayon in this binary"));
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn bf16_training_runs_in_bf16_and_learns() {
    let _serial = one_thread();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = training_config(dir.path(), &dir.path().join("data"), "bf16", 40, 40);
    cfg.precision = ramdepth_train::config::Precision::Bf16;
    let device = cfg.inner_device().unwrap();
    assert_eq!(device.settings().float_dtype, FloatDType::BF16);
    assert_eq!(ramdepth_model::RamDepthConfig::tiny().init(&device).update.head1.weight.val().dtype(), DType::F32, "master weights");

    let report = train_quietly(&cfg, StartOptions::default());
    let losses = logged_losses(&report.run_dir);
    assert_eq!(report.skipped_steps, 0, "bf16 steps went non-finite");
    let (first, last) = (losses[..5].iter().sum::<f64>() / 5.0, losses[losses.len() - 5..].iter().sum::<f64>() / 5.0);
    assert!(last < 0.8 * first, "bf16 loss did not fall: {first:.3} → {last:.3}");

    // The geometry stays in f32: at 160×128 the 1/8 grid has 320 cells, past
    // the 256 up to which bf16 holds integers, yet the prediction agrees
    // with the same weights run in f32 (on ndarray) to bf16's precision.
    let ckpt = report.run_dir.join("checkpoints").join(ramdepth_train::checkpoint::step_name(40));
    let f32_device = ramdepth_runtime::device_by_name("ndarray").unwrap();
    let (half, _) = ramdepth_apps::interchange::load_model(&ckpt, None, &device).unwrap();
    // ndarray has no bf16: hand it the weights converted to f32.
    let mut full = ramdepth_model::RamDepthConfig::tiny().init(&f32_device);
    let weights = ramdepth_tests::safetensors_f32(&ramdepth_tests::state_dict(&half));
    ramdepth_model::weights::load_safetensors_bytes(&mut full, weights, "bf16 weights as f32").unwrap();
    assert_eq!(full.update.head1.weight.val().dtype(), DType::F32);
    let views = ramdepth_tests::random_views(2, 128, 160, &f32_device);
    let on = |t: &burn::tensor::Tensor<5>| burn::tensor::Tensor::<5>::from_data(t.to_data(), &device);
    let on4 = |t: &burn::tensor::Tensor<4>| burn::tensor::Tensor::<4>::from_data(t.to_data(), &device);
    let half_views = ramdepth_model::Views {
        reference: on4(&views.reference),
        sources: on(&views.sources),
        intrinsics: on4(&views.intrinsics),
        poses: on4(&views.poses),
        cameras: None,
    };
    let a = ramdepth_tests::host(&half.infer(&half_views, 4).depth());
    let b = ramdepth_tests::host(&full.infer(&views, 4).depth());
    let err = ramdepth_tests::relative_l2(&a, &b);
    assert!(err < 0.03, "bf16 inference differs from f32 by {err:.4} (relative L2)");

    // Once used, the device keeps its precision: asking for another is refused.
    let e = ramdepth_runtime::device::device_with_precision("flex", "f32").unwrap_err().to_string();
    assert!(e.contains("before anything runs"), "{e}");
    assert!(ramdepth_runtime::device::device_with_precision("flex", "f64").unwrap_err().to_string().contains("unknown precision"));
}

/// The precision policy (`ramdepth_model::precision`) on a bf16 device:
/// the learned features in bf16; the geometry, the projected coordinates,
/// the depth state, the predictions, the keyframe scores and the loss in
/// f32. Each assertion fails if that part runs in bf16.
#[test]
fn the_policy_keeps_geometry_depth_scores_and_loss_in_f32() {
    let _serial = one_thread();
    use ramdepth_model::geometry::{project, source_geometries};
    let device = ramdepth_runtime::device::device_with_precision("flex", "bf16").unwrap().autodiff();
    let model = ramdepth_model::RamDepthConfig::tiny().init(&device);
    let views = ramdepth_tests::random_views(2, 64, 80, &device);
    let ops = ramdepth_model::Ops::choose(&device, DType::BF16);
    let encoded = model.encode(&views, &ops);
    assert_eq!(encoded.reference_features.dtype(), DType::BF16, "the features follow the run's precision");
    let [_, _, h, w] = encoded.reference_features.dims();
    let geometry = source_geometries(&views.intrinsics, &views.poses, h, w);
    assert_eq!(geometry[0].rays.dtype(), DType::F32, "geometry");
    let depth_bf16 = burn::tensor::Tensor::<4>::ones([1, 1, h, w], &device);
    assert_eq!(depth_bf16.dtype(), DType::BF16);
    assert_eq!(project(depth_bf16, &geometry[0]).dtype(), DType::F32, "projected coordinates");
    let prediction = model.forward(&views, 4, ramdepth_model::Upsampling::EveryIteration);
    assert_eq!(prediction.depth_low.dtype(), DType::F32, "depth state");
    assert!(prediction.depths.iter().all(|d| d.dtype() == DType::F32), "predictions");
    assert_eq!(prediction.scores.dtype(), DType::F32, "scores");
    let gt = burn::tensor::Tensor::<4>::ones([1, 1, 64, 80], &device);
    assert_eq!(gt.dtype(), DType::BF16);
    assert_eq!(ramdepth_train::sequence_loss(&prediction.depths, gt.clone(), 0.8).dtype(), DType::F32, "loss");

    // The epipolar window's frame is geometry too: its grid and offsets
    // in f32 beside the bf16 features, in a training step.
    let mut config = ramdepth_model::RamDepthConfig::tiny();
    config.window = Some(ramdepth_model::window::Window::Epipolar);
    config.epipolar_step = Some(0.1);
    let epipolar = config.init(&device);
    let prediction = epipolar.forward(&views, 4, ramdepth_model::Upsampling::EveryIteration);
    let loss = ramdepth_train::sequence_loss(&prediction.depths, gt, 0.8);
    assert_eq!(loss.dtype(), DType::F32, "epipolar loss");
    let grads = loss.backward();
    let g = epipolar.update.head1.weight.val().grad(&grads).expect("a gradient of the update head");
    assert!(g.abs().sum().into_scalar::<f32>().is_finite(), "finite epipolar gradients");
}

/// bf16's accuracy on the parity fixture: its network and inputs run in
/// bf16 against the fixture's f32 depth (the PyTorch reference). Stated,
/// per pixel, as |D_bf16 − D_f32| / |D_f32|: median and 99th percentile,
/// measured 2.6e-3 and 8.2e-3 (flex); the bounds, 1e-2 and 3e-2, leave
/// room for other backends' rounding.
#[test]
fn bf16_depth_on_the_fixture_is_within_its_stated_accuracy() {
    let _serial = one_thread();
    let fx = ramdepth_tests::Fixture::load();
    use burn::module::{Module, ModuleMapper, Param};
    use burn::tensor::Tensor;
    struct ToBf16;
    impl ModuleMapper for ToBf16 {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.cast(FloatDType::BF16))
        }
    }
    let device = ramdepth_runtime::device::device_with_precision("flex", "bf16").unwrap();
    // The fixture's f32 weights and inputs, rounded to bf16.
    let model = ramdepth_tests::fixture_model(&fx, &device).map(&mut ToBf16);
    let v = ramdepth_tests::fixture_views(&fx, &device);
    let bf16 = |t: Tensor<4>| t.cast(FloatDType::BF16);
    let views = ramdepth_model::Views {
        reference: bf16(v.reference),
        sources: v.sources.cast(FloatDType::BF16),
        intrinsics: v.intrinsics,
        poses: v.poses,
        cameras: None,
    };
    let iterations = fx.int("input.iters") as usize;
    let prediction = model.forward(&views, iterations, ramdepth_model::Upsampling::EveryIteration);
    let last = iterations - 1;
    let got = ramdepth_tests::host(&prediction.depths[last]);
    let (want, _) = fx.array(&format!("eval.depth.{last}"));
    let mut rel: Vec<f64> = got.iter().zip(&want).map(|(g, w)| ((g - w) as f64).abs() / (*w as f64).abs().max(1e-6)).collect();
    rel.sort_by(f64::total_cmp);
    let (median, p99) = (rel[rel.len() / 2], rel[rel.len() * 99 / 100]);
    eprintln!("bf16 against f32 on the fixture: median {median:.2e}, 99th percentile {p99:.2e} over {} pixels", rel.len());
    assert!(median <= 1e-2 && p99 <= 3e-2, "median {median:.2e}, 99th percentile {p99:.2e}");
}

/// The weights stay f32 on a bf16 device, and so do their gradients: an
/// AdamW step of 1e-5 moves weights of magnitude 0.01 and more by less
/// than bf16 can resolve (2⁻⁹ of their size), and each of them that has a
/// gradient moves. With the weights in bf16 every one of these updates
/// would round away.
#[test]
fn updates_below_bf16_resolution_reach_the_master_weights() {
    let _serial = one_thread();
    use burn::optim::{AdamWConfig, GradientsParams};
    let device = ramdepth_runtime::device::device_with_precision("flex", "bf16").unwrap().autodiff();
    let model = ramdepth_model::RamDepthConfig::tiny().init(&device);
    // The update head's first convolution, which every depth gets a
    // gradient through (but for channels whose ReLU an untrained model
    // leaves off everywhere). Not the feature encoder: its gradient comes
    // only through the correlation lookups, which an untrained model's depth
    // (often negative here) can leave all outside the sources, and then it
    // is exactly zero.
    let weight = |m: &ramdepth_model::RamDepth| m.update.head0.weight.val();
    assert_eq!(weight(&model).dtype(), DType::F32);
    let views = ramdepth_tests::random_views(2, 64, 80, &device);
    let prediction = model.forward(&views, 2, ramdepth_model::Upsampling::EveryIteration);
    let gt = burn::tensor::Tensor::<4>::ones([1, 1, 64, 80], &device).mul_scalar(2.0);
    let grads = ramdepth_train::sequence_loss(&prediction.depths, gt, 0.8).backward();
    let gradient = weight(&model).grad(&grads).expect("a gradient of the update head");
    assert_eq!(gradient.dtype(), DType::F32, "the weights' gradient");
    let gradient = ramdepth_tests::host(&gradient);
    let grads = GradientsParams::from_grads(grads, &model);
    let before = ramdepth_tests::host(&weight(&model));
    let model = AdamWConfig::new().init().step(1e-5, model, grads);
    let after = ramdepth_tests::host(&weight(&model));
    let large: Vec<(f32, f32)> =
        before.iter().zip(&after).zip(&gradient).filter(|((w, _), g)| w.abs() >= 0.01 && **g != 0.0).map(|((w, v), _)| (*w, *v)).collect();
    assert!(large.len() > 100, "{} weights of magnitude 0.01 or more with a gradient", large.len());
    let moved = large.iter().filter(|(w, v)| w != v).count();
    assert_eq!(moved, large.len(), "{moved} of {} weights moved", large.len());
    let fine = large.iter().filter(|(w, v)| (v - w).abs() < w.abs() / 512.0).count();
    assert_eq!(fine, large.len(), "every step is below bf16's resolution");
}

/// A bf16 run killed after a checkpoint and resumed ends with the weights
/// and losses of an uninterrupted one, bit for bit: the checkpoint holds
/// the f32 weights and optimizer state, and they come back in f32.
#[test]
fn a_bf16_run_killed_and_resumed_matches_an_uninterrupted_one() {
    let _serial = one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let config = |name: &str| {
        let mut c = training_config(tmp.path(), &data, name, 8, 4);
        c.precision = ramdepth_train::config::Precision::Bf16;
        c
    };
    let (whole, split) = (config("whole"), config("split"));
    train_quietly(&whole, StartOptions::default());
    assert_eq!(train_quietly(&split, StartOptions { stop_after: Some(4), ..Default::default() }).steps, 4);
    assert_eq!(train_quietly(&split, StartOptions { resume: true, ..Default::default() }).steps, 8);
    assert_eq!(logged_losses(&whole.run_dir()), logged_losses(&split.run_dir()), "the same losses step by step");
    let device = whole.inner_device().unwrap();
    let mc = whole.model.resolve().unwrap();
    let last = |c: &ramdepth_train::config::RunConfig| {
        let ckpt = ramdepth_train::checkpoint::step_checkpoints(&c.run_dir().join("checkpoints")).pop().unwrap();
        ramdepth_train::checkpoint::load_checkpoint_model(&ckpt, &mc, &device).unwrap()
    };
    let (a, b) = (flat_parameters(&last(&whole)), flat_parameters(&last(&split)));
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "tensor {i} differs between the uninterrupted and the resumed run");
    }
}

/// A bf16 convolution (the model's operations on a bf16 device: features
/// in bf16, the f32 master weights cast to bf16 where used) against the
/// same convolution in f32, forward and both gradients. bf16 rounds to
/// 2⁻⁹ of a value; a sum of 72 rounded products, and its gradients, stay
/// within 1 % relative L2 (measured 1.6·10⁻³ for all three on flex).
#[test]
fn bf16_convolutions_and_their_gradients_agree_with_f32() {
    let _serial = one_thread();
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::PaddingConfig2d;
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    use burn::tensor::{Distribution, Tensor};
    use ramdepth_tests::{host, relative_l2};
    let device = ramdepth_runtime::device::device_with_precision("flex", "bf16").unwrap().autodiff();
    device.seed(7);
    let conv = Conv2dConfig::new([8, 16], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(&device);
    let conv = ramdepth_model::precision::master_weights(conv);
    assert_eq!(conv.weight.val().dtype(), DType::F32, "master weights");
    let x = Tensor::<4>::random([2, 8, 12, 16], Distribution::Normal(0.0, 1.0), &device);
    assert_eq!(x.dtype(), DType::BF16, "features in the run's precision");
    let upstream = Tensor::<4>::random([2, 16, 12, 16], Distribution::Normal(0.0, 1.0), &device).cast(FloatDType::F32);

    let ops = ramdepth_model::Ops::for_device(&device);
    let x16 = x.clone().detach().require_grad();
    let y16 = ops.conv(&conv, x16.clone(), ramdepth_model::ops::Activation::Identity);
    assert_eq!(y16.dtype(), DType::BF16);
    let g16 = (y16.clone().cast(FloatDType::F32) * upstream.clone()).sum().backward();

    let x32 = x.cast(FloatDType::F32).detach().require_grad();
    let (w32, b32) = (conv.weight.val(), conv.bias.as_ref().unwrap().val());
    let y32 = conv2d(x32.clone(), w32.clone(), Some(b32), ConvOptions::new([1, 1], [1, 1], [1, 1], 1));
    let g32 = (y32.clone() * upstream).sum().backward();

    let output = relative_l2(&host(&y16.cast(FloatDType::F32)), &host(&y32));
    let weight = relative_l2(&host(&conv.weight.val().grad(&g16).unwrap()), &host(&w32.grad(&g32).unwrap()));
    let input = relative_l2(&host(&x16.grad(&g16).unwrap().cast(FloatDType::F32)), &host(&x32.grad(&g32).unwrap()));
    println!("bf16 convolution against f32, relative L2: output {output:.2e}, weight gradient {weight:.2e}, input gradient {input:.2e}");
    for (what, error) in [("output", output), ("weight gradient", weight), ("input gradient", input)] {
        assert!(error < 1e-2, "{what}: relative L2 {error:.2e}");
        assert!(error > 0.0, "{what}: identical to f32, so not computed in bf16");
    }
}
