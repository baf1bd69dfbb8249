//! Parity with the independent PyTorch implementation
//! (`tests/fixtures/parity_tiny.safetensors`, the tiny config of
//! `docs/model.md`).
//!
//! Tolerances (`docs/model.md`, "Tolerances"; never loosened): inference outputs within an
//! absolute error of 1e-4 relative to max(1, |value|); the training loss
//! within 1e-5 relative; each gradient within 1e-3 relative L2 error.

use burn::tensor::{DType, Device, Tensor};
use ramdepth_kernels::onednn;
use ramdepth_model::geometry::{project, source_geometries};
use ramdepth_model::{Ops, RamDepth, Upsampling, Views};
use ramdepth_tests::{fixture_model, fixture_views, for_each_device, host, max_abs_error, relative_l2, Fixture};

const EVAL_TOL: f32 = 1e-4;
const LOSS_TOL: f32 = 1e-5;
const GRAD_TOL: f32 = 1e-3;

fn model(fx: &Fixture, device: &Device) -> RamDepth {
    fixture_model(fx, device)
}

fn views(fx: &Fixture, device: &Device) -> Views {
    fixture_views(fx, device)
}

fn check(name: &str, actual: &Tensor<4>, fx: &Fixture, key: &str) {
    let (expected, shape) = fx.array(key);
    let err = max_abs_error(actual, &expected, &shape);
    assert!(err <= EVAL_TOL, "{name}: {key} differs by {err:.3e} (tolerance {EVAL_TOL:.0e})");
}

#[test]
fn projection_matches_fixture() {
    let fx = Fixture::load();
    for_each_device(|name, device, _| {
        let v = views(&fx, &device);
        let depth: Tensor<4> = fx.tensor("project.depth", &device);
        let [_, _, h, w] = depth.dims();
        let geometry = source_geometries(&v.intrinsics, &v.poses, h, w);
        check(name, &project(depth, &geometry[0]), &fx, "project.uv");
    });
}

#[test]
fn inference_matches_fixture() {
    let fx = Fixture::load();
    let iterations = fx.int("input.iters") as usize;
    for_each_device(|name, device, path| {
        let ops = Ops::new(&device, DType::F32, path).unwrap();
        let model = model(&fx, &device);
        let v = views(&fx, &device);
        check(name, &model.encode(&v, &ops).reference_features, &fx, "eval.feature_reference");
        let prediction = model.forward_with(&v, iterations, Upsampling::EveryIteration, &ops);
        assert_eq!(prediction.depths.len(), iterations);
        for (s, d) in prediction.depths.iter().enumerate() {
            check(name, d, &fx, &format!("eval.depth.{s}"));
        }
        let (expected, shape) = fx.array("eval.scores");
        let err = max_abs_error(&prediction.scores, &expected, &shape);
        assert!(err <= EVAL_TOL, "{name}: eval.scores differs by {err:.3e}");
        // Inference that upsamples only the last iteration gives the same
        // depth and scores.
        let last = model.forward_with(&v, iterations, Upsampling::LastOnly, &ops);
        assert_eq!(last.depths.len(), 1);
        check(name, &last.depth(), &fx, &format!("eval.depth.{}", iterations - 1));
        let err = max_abs_error(&last.scores, &expected, &shape);
        assert!(err <= EVAL_TOL, "{name}: eval.scores (last only) differs by {err:.3e}");
    });
}

#[test]
fn training_step_matches_fixture() {
    let fx = Fixture::load();
    let iterations = fx.int("input.iters") as usize;
    for_each_device(|name, device, path| {
        let device = device.autodiff();
        let ops = Ops::new(&device, DType::F32, path).unwrap();
        let model = model(&fx, &device);
        let v = views(&fx, &device);
        let prediction = model.forward_with(&v, iterations, Upsampling::EveryIteration, &ops);
        let loss = ramdepth_train::sequence_loss(&prediction.depths, fx.tensor("train.gt", &device), 0.8);
        let (expected, _) = fx.array("train.loss");
        let got = host(&loss)[0];
        let rel = (got - expected[0]).abs() / expected[0].abs();
        assert!(rel <= LOSS_TOL, "{name}: loss {got} vs {} (relative {rel:.3e})", expected[0]);

        let grads = loss.backward();
        let named = ramdepth_train::grads::named_gradients(&model, &grads);
        let keys: Vec<String> = fx.keys().into_iter().filter(|k| k.starts_with("train.grad.")).collect();
        assert!(!keys.is_empty());
        for key in keys {
            let param = key.trim_start_matches("train.grad.");
            let (expected, shape) = fx.array(&key);
            let (got, got_shape) = named.get(param).unwrap_or_else(|| panic!("{name}: no gradient for {param}"));
            assert_eq!(got_shape, &shape, "{name}: gradient shape of {param}");
            let err = relative_l2(got, &expected);
            assert!(err <= GRAD_TOL, "{name}: gradient of {param} off by {err:.3e} relative L2");
        }
    });
}

/// Where `.ci/run` installed oneDNN (`RAMDEPTH_REQUIRE_ONEDNN=1`), the
/// flex tests above ran on it: it must have loaded.
#[test]
fn onednn_loads_where_required() {
    ramdepth_tests::configure_onednn();
    if ramdepth_tests::onednn_required() {
        assert!(onednn::available(), "{}", onednn::status());
        println!("convolutions: {}", onednn::status());
        let paths = Ops::available(&Device::flex(), DType::F32);
        assert!(paths.iter().any(|o| o.path() == ramdepth_model::Path::FlexOnednn), "the oneDNN path is among those tested");
    }
}

/// The same parity tests on oneDNN 3.x where one is at hand besides the
/// system's library (`RAMDEPTH_ONEDNN3_LIBRARY`; `.ci/run` provides it):
/// both C APIs are bound, and each must pass.
#[test]
fn parity_holds_on_onednn_3x() {
    let Some(out) = ramdepth_tests::rerun_with_onednn3("") else { return };
    assert!(out.contains("convolutions: oneDNN 3."), "the re-run did not load oneDNN 3.x:\n{out}");
    // Every test of this binary ran there and passed (this one returns at once).
    let passed = out.split("test result: ok. ").nth(1).and_then(|rest| rest.split(' ').next()).and_then(|n| n.parse::<usize>().ok());
    assert!(passed.is_some_and(|n| n >= 5), "{out}");
}

/// Training batches go to the device as 8-bit images and are widened and
/// normalised there (as bytes, or packed in 32-bit words where the device
/// holds no bytes): on every device the same values as the float batch of
/// the same images, to the rounding of one normalisation (1e-6).
#[test]
fn eight_bit_batches_match_float_batches_on_every_device() {
    use ramdepth_data::{DatasetKind, DepthMap, Image, MultiViewBatcher, MultiViewSample, SampleId, ViewId};
    let image = |offset: usize| Image { width: 16, height: 16, data: (0..768).map(|i| ((i + offset) % 256) as f32 / 255.0).collect() };
    let identity = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let sample = MultiViewSample {
        reference: image(0),
        sources: vec![image(7), image(91)],
        intrinsics: vec![[[8.0, 0.0, 8.0], [0.0, 8.0, 8.0], [0.0, 0.0, 1.0]]; 3],
        extrinsics: vec![identity; 3],
        depth: DepthMap::from_raw(16, 16, vec![1.0; 256]),
        scale: 1.0,
        id: SampleId {
            dataset: DatasetKind::Dtu,
            scene: "scan1".into(),
            reference: ViewId::new(0),
            sources: vec![ViewId::new(1), ViewId::new(2)],
            light: None,
        },
    };
    for (name, device) in ramdepth_tests::devices() {
        // Which way the bytes went: to the device, or widened on the host first.
        println!("{name}: 8-bit images {}", if ramdepth_data::batch::holds_bytes(&device) { "uploaded as bytes" } else { "uploaded packed in 32-bit words" });
        let eight = MultiViewBatcher::training(false).try_batch(std::slice::from_ref(&sample), &device).unwrap();
        let float = MultiViewBatcher::default().try_batch(std::slice::from_ref(&sample), &device).unwrap();
        for (what, a, b) in [("reference", host(&eight.reference), host(&float.reference)), ("sources", host(&eight.sources), host(&float.sources))] {
            let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(err <= 1e-6, "{name}: 8-bit {what} differ from the float batch's by {err:.2e}");
        }
    }
}
