//! Every path of the seam ([`crate::ops`]) against burn's own operations:
//! whole forwards and training steps, the lookup, the convex combination
//! and the convolutions, with their gradients.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Bool, Distribution, Gradients};

use burn::tensor::{DType, Device, Tensor, TensorData};

use crate::correlation::CorrelationVolume;

use crate::config::RamDepthConfig;
use crate::model::RamDepth;
use crate::model::{Upsampling, Views};
use crate::ops::*;
use crate::test_util::{onednn_loaded, randomise_batch_norm, relative_l2};
use crate::upsample::convex_combination_composed;

fn max_scaled_error<const D: usize>(a: Tensor<D>, r: Tensor<D>) -> f32 {
    ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>()
}

/// The paths besides burn's that run on `device` (and a note where
/// oneDNN is missing and not required).
fn fast_paths(device: &Device) -> Vec<Ops> {
    onednn_loaded();
    Ops::available(device, DType::F32).into_iter().filter(|o| o.path() != Path::Burn).collect()
}

/// Two images of three sources each, translated sideways and forwards.
fn views(h: usize, w: usize, device: &Device) -> Views {
    let (b, n) = (2, 3);
    let k = [40.0, 0.0, w as f32 / 2.0, 0.0, 40.0, h as f32 / 2.0, 0.0, 0.0, 1.0];
    let intrinsics: Vec<f32> = (0..b * (n + 1)).flat_map(|_| k).collect();
    let poses: Vec<f32> = (0..b * n)
        .flat_map(|i| {
            let t = [0.1 * (i % n + 1) as f32, 0.02, -0.05 * (i / n) as f32];
            [1.0, 0.0, 0.0, t[0], 0.0, 1.0, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0]
        })
        .collect();
    let image = |shape: [usize; 4]| Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), device);
    Views {
        reference: image([b, 3, h, w]),
        sources: image([b, n * 3, h, w]).reshape([b, n, 3, h, w]),
        intrinsics: Tensor::from_data(TensorData::new(intrinsics, [b, n + 1, 3, 3]), device),
        poses: Tensor::from_data(TensorData::new(poses, [b, n, 4, 4]), device),
        cameras: None,
    }
}

/// A model whose BatchNorms hold running statistics far from their
/// initial ones, so that a folding or normalisation bug shows.
fn model(cfg: &RamDepthConfig, device: &Device) -> RamDepth {
    let mut model = cfg.init(device);
    for encoder in [&mut model.feature_encoder, &mut model.reference_encoder] {
        randomise_batch_norm(&mut encoder.stem.bn);
        for block in encoder.stages.iter_mut().flatten() {
            randomise_batch_norm(&mut block.bn1);
            randomise_batch_norm(&mut block.bn2);
            if let Some(d) = &mut block.downsample {
                randomise_batch_norm(&mut d.bn);
            }
        }
    }
    if let Some(o) = &mut model.offsets {
        randomise_batch_norm(&mut o.conv.bn);
    }
    model
}

fn configs() -> Vec<(&'static str, RamDepthConfig)> {
    let mut fixed_grid = RamDepthConfig::tiny();
    fixed_grid.deformable = false;
    let mut bilinear = RamDepthConfig::tiny();
    bilinear.convex_upsampling = false;
    let epipolar = RamDepthConfig::tiny().with_initial_step(Some(0.5)).with_window(Some(crate::window::Window::Epipolar));
    let epipolar_fixed_grid = fixed_grid.clone().with_window(Some(crate::window::Window::Epipolar)).with_epipolar_step(Some(0.1));
    vec![
        ("tiny", RamDepthConfig::tiny().with_initial_step(Some(0.5))),
        ("paper", RamDepthConfig::paper()),
        ("fixed grid", fixed_grid),
        ("bilinear upsampling", bilinear),
        ("epipolar window", epipolar.with_epipolar_step(Some(0.1))),
        ("epipolar window, one-pixel steps, fixed grid", epipolar_fixed_grid.with_epipolar_step(None)),
    ]
}

/// Inference on every path against burn's composition on flex, for the
/// tiny and the paper config and two ablations, more iterations than
/// sources, a batch of two: every iteration's depth, the 1/8 depth and
/// the keyframe scores within 1e-4 of max(1, |value|); the upsampling of
/// the last iteration only gives the same.
#[test]
fn every_path_equals_burn_in_inference() {
    let device = Device::flex();
    let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
    for (name, cfg) in configs() {
        let model = model(&cfg, &device);
        let views = views(32, 48, &device);
        let reference = model.forward_with(&views, 5, Upsampling::EveryIteration, &burn);
        assert!(reference.depth_low.clone().abs().max().into_scalar::<f32>() > 1e-3, "{name}: the depth moved");
        for ops in fast_paths(&device) {
            let what = format!("{name} on {}", ops.path().name());
            let every = model.forward_with(&views, 5, Upsampling::EveryIteration, &ops);
            for (s, (d, r)) in every.depths.iter().zip(&reference.depths).enumerate() {
                let err = max_scaled_error(d.clone(), r.clone());
                assert!(err < 1e-4, "{what}: depth of iteration {s} differs by {err}");
            }
            let low = max_scaled_error(every.depth_low.clone(), reference.depth_low.clone());
            let scores = max_scaled_error(every.scores.clone(), reference.scores.clone());
            assert!(low < 1e-4 && scores < 1e-4, "{what}: 1/8 depth {low}, scores {scores}");
            let last = model.forward_with(&views, 5, Upsampling::LastOnly, &ops);
            let err = max_scaled_error(last.depth(), reference.depth()) + max_scaled_error(last.scores, reference.scores.clone());
            assert!(err < 2e-4, "{what}: last-only inference differs by {err}");
        }
    }
}

struct Grads<'a>(&'a Gradients, Vec<String>, BTreeMap<String, Tensor<1>>);

impl ModuleVisitor for Grads<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.1.push(name.into());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.1.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = param.val().grad(self.0) {
            let n: usize = g.dims().iter().product();
            self.2.insert(self.1.join("."), g.reshape([n]));
        }
    }
}

fn gradients(model: &RamDepth, grads: &Gradients) -> BTreeMap<String, Tensor<1>> {
    let mut visitor = Grads(grads, Vec::new(), BTreeMap::new());
    model.visit(&mut visitor);
    visitor.2
}

/// Training on every path against burn's composition on flex with
/// autodiff (the tiny config and the two ablations, batch statistics,
/// three iterations over three sources, every iteration upsampled): the
/// L1 loss of all iterations within 1e-5 relative, and the gradient of
/// every parameter within 1e-4 relative L2 (each operation alone is
/// within 1e-5; these are sums through the whole network). A bias
/// followed by a BatchNorm has a zero gradient up to rounding, so each
/// error is relative to the larger of the parameter's gradient norm and
/// 1e-3 of the whole gradient's.
#[test]
fn every_path_equals_burn_in_training() {
    let device = Device::flex().autodiff();
    let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
    for (name, cfg) in configs().into_iter().filter(|(n, _)| *n != "paper") {
        // The gradient is not continuous where a ReLU's input or a lookup
        // position lies within rounding of a kink (zero, a cell edge):
        // two summation orders can fall on either side, and the early
        // layers' gradients then differ by up to ~1e-4 of the total
        // (in about one draw of twenty per config here). A wrong kernel
        // differs on every draw, so each config gets three draws and
        // must agree on one of them.
        let mut failures = Vec::new();
        for _ in 0..3 {
            match training_paths_agree(name, &cfg, &burn, &device) {
                Ok(()) => break,
                Err(e) => failures.push(e),
            }
        }
        assert!(failures.len() < 3, "{name}: no draw agrees:\n{}", failures.join("\n"));
    }
}

/// One draw of [`every_path_equals_burn_in_training`]: model, views,
/// target; the loss within 1e-5 and each parameter's gradient within
/// 1e-4 relative L2 (against the larger of its norm and 1e-3 of the
/// whole gradient's) on every fast path.
fn training_paths_agree(name: &str, cfg: &RamDepthConfig, burn: &Ops, device: &Device) -> Result<(), String> {
    let model = model(cfg, device);
    let views = views(32, 48, device);
    let target = Tensor::<4>::random([2, 1, 32, 48], Distribution::Uniform(0.5, 2.0), device);
    let loss = |ops: &Ops| {
        let p = model.forward_with(&views, 3, Upsampling::EveryIteration, ops);
        p.depths.into_iter().map(|d| (d - target.clone()).abs().mean()).reduce(|a, b| a + b).unwrap()
    };
    let reference = loss(burn);
    let reference_value = reference.clone().into_scalar::<f32>();
    let reference_grads = gradients(&model, &reference.backward());
    assert!(reference_grads.len() > 20, "{name}: gradients of every layer");
    for ops in fast_paths(device) {
        let what = format!("{name} on {}", ops.path().name());
        let ours = loss(&ops);
        let value = ours.clone().into_scalar::<f32>();
        assert!((value - reference_value).abs() <= 1e-5 * reference_value.abs(), "{what}: loss {value} against {reference_value}");
        let grads = gradients(&model, &ours.backward());
        assert_eq!(grads.len(), reference_grads.len(), "{what}: the same parameters get gradients");
        let norm = |t: &Tensor<1>| t.clone().powf_scalar(2.0).sum().sqrt().into_scalar::<f32>();
        let total = reference_grads.values().map(|g| norm(g).powi(2)).sum::<f32>().sqrt();
        for (key, r) in &reference_grads {
            let err = norm(&(grads[key].clone() - r.clone())) / norm(r).max(1e-3 * total);
            if err >= 1e-4 {
                return Err(format!("{what}: gradient of {key} off by {err} (relative L2)"));
            }
        }
    }
    Ok(())
}

/// The lookup on every path against burn's gather version, through the
/// volume's matmul: samples inside, across and outside the grid edges,
/// projections behind the camera (−1e4), with and without offsets. The
/// output within 1e-5 per element; under autodiff the gradients of both
/// feature maps, the coordinates and the offsets within 1e-5 relative L2.
#[test]
fn lookup_paths_match_the_gather_version_with_gradients() {
    for device in [Device::flex(), Device::flex().autodiff()] {
        let training = device.is_autodiff();
        let (b, f, h, w, radius) = (2, 8, 5, 7, 2);
        let z = (2 * radius + 1) * (2 * radius + 1);
        let normal = Distribution::Normal(0.0, 1.0);
        let leaf = |t: Tensor<4>| if training { t.require_grad() } else { t };
        let f0 = leaf(Tensor::<4>::random([b, f, h, w], normal, &device));
        let f1 = leaf(Tensor::<4>::random([b, f, h, w], normal, &device));
        let xy = Tensor::<4>::random([b, h, w, 2], Distribution::Uniform(-3.0, 9.0), &device);
        let behind: Vec<bool> = (0..b * h * w * 2).map(|i| (i / 2) % 3 == 0).collect();
        let mask = Tensor::<4, Bool>::from_data(TensorData::new(behind, [b, h, w, 2]), &device);
        let coords = leaf(xy.mask_fill(mask, -1e4).detach());
        let offsets = leaf(Tensor::<4>::random([b, 2 * z, h, w], Distribution::Normal(0.0, 1.5), &device));
        let g = Tensor::<4>::random([b, z, h, w], normal, &device);
        for ops in fast_paths(&device) {
            for with_offsets in [false, true] {
                // One graph each: burn's backward consumes the graph it runs.
                let volume = || CorrelationVolume::new(f0.clone(), f1.clone());
                let off = with_offsets.then(|| offsets.clone());
                let ours = volume().lookup(coords.clone(), off.clone(), radius, &ops);
                let gather = volume().lookup_gather(coords.clone(), off, radius);
                let err = (ours.clone() - gather.clone()).abs().max().into_scalar::<f32>();
                assert!(err < 1e-5, "{:?}: lookups differ by {err}", ops.path());
                if !training {
                    continue;
                }
                let (go, gg) = ((ours * g.clone()).sum().backward(), (gather * g.clone()).sum().backward());
                let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
                let mut pairs = vec![("reference features", &f0), ("source features", &f1), ("coordinates", &coords)];
                if with_offsets {
                    pairs.push(("offsets", &offsets));
                }
                for (what, t) in pairs {
                    let e = relative_l2(grad(t, &go), grad(t, &gg));
                    assert!(e < 1e-5, "{what} (offsets: {with_offsets}): gradients differ by {e} (relative L2)");
                }
            }
        }
    }
}

/// The convex combination on every path against burn's composition,
/// with logits spread over ±10 and depths of both signs: within 1e-5 of
/// max(1, |v|), and under autodiff the gradients of the mask and the
/// depth within 1e-5 relative L2.
#[test]
fn convex_paths_match_the_composition_with_gradients() {
    for device in [Device::flex(), Device::flex().autodiff()] {
        let leaf = |shape: [usize; 4], std: f64| {
            let t = Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device);
            if device.is_autodiff() {
                t.require_grad()
            } else {
                t
            }
        };
        let (mask, depth) = (leaf([2, 9 * 64, 5, 7], 10.0), leaf([2, 1, 5, 7], 2.0));
        let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
        for ops in fast_paths(&device) {
            let composition = |mask: Tensor<4>, depth| convex_combination_composed(mask.mul_scalar(0.25), depth);
            let ours = ops.convex_combination(mask.clone(), depth.clone(), 0.25, composition);
            let composed = burn.convex_combination(mask.clone(), depth.clone(), 0.25, composition);
            assert_eq!(ours.dims(), [2, 1, 40, 56]);
            let err = max_scaled_error(ours.clone(), composed.clone());
            assert!(err < 1e-5, "{:?}: the combinations differ by {err}", ops.path());
            if device.is_autodiff() {
                let g = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
                let (go, gc) = ((ours * g.clone()).sum().backward(), (composed * g).sum().backward());
                for (what, t) in [("mask", &mask), ("depth", &depth)] {
                    let err = relative_l2(t.grad(&go).expect("a gradient"), t.grad(&gc).expect("a gradient"));
                    assert!(err < 1e-5, "gradient of the {what} differs by {err}");
                }
            }
        }
    }
}

/// Convolutions of the model's shapes (strided, 1×1, 7×7, 1-D, few and
/// many channels) and each activation on every path against burn's:
/// within 1e-4 of max(1, |v|); under autodiff the input's and the
/// weight's gradients within 1e-5 relative L2. Then the split by input
/// channels against the convolution of the concatenation.
#[test]
fn convolutions_on_every_path_match_burn() {
    let shapes: [(usize, usize, [usize; 2], usize); 6] =
        [(3, 8, [7, 7], 2), (16, 24, [3, 3], 2), (8, 12, [1, 1], 2), (40, 24, [1, 5], 1), (32, 8, [3, 3], 1), (24, 1, [3, 3], 1)];
    for device in [Device::flex(), Device::flex().autodiff()] {
        let training = device.is_autodiff();
        let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
        for (cin, cout, kernel, stride) in shapes {
            let conv = crate::layers::conv(cin, cout, kernel, stride, &device);
            let x = Tensor::<4>::random([2, cin, 11, 14], Distribution::Normal(0.0, 1.0), &device);
            let x = if training { x.require_grad() } else { x };
            for activation in [Activation::Identity, Activation::Relu, Activation::Sigmoid, Activation::Tanh] {
                for ops in fast_paths(&device) {
                    let what = format!("{cin}→{cout} {kernel:?} /{stride} {activation:?} on {}", ops.path().name());
                    // Each backward consumes its graph: a reference per comparison.
                    let reference = burn.conv(&conv, x.clone(), activation);
                    let ours = ops.conv(&conv, x.clone(), activation);
                    let err = max_scaled_error(ours.clone(), reference.clone());
                    assert!(err < 1e-4, "{what}: error {err}");
                    if training {
                        // Where a pre-activation lies within rounding of
                        // zero, ReLU's derivative may flip between the two
                        // sums (one flip among these ~10³ outputs is a few
                        // per cent of the gradient: seen once on CI). The
                        // subgradient at a tie is a free choice, so the
                        // reference takes our side of it, as the kernels'
                        // own test does; the outputs are compared above.
                        let reference = match activation {
                            Activation::Relu => burn.conv(&conv, x.clone(), Activation::Identity) * ours.clone().detach().greater_elem(0.0).float(),
                            _ => reference,
                        };
                        let g = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
                        let (go, gr) = ((ours * g.clone()).sum().backward(), (reference.clone() * g).sum().backward());
                        let w = conv.weight.val();
                        let dx = relative_l2(x.grad(&go).unwrap(), x.grad(&gr).unwrap());
                        let dw = relative_l2(w.grad(&go).unwrap(), w.grad(&gr).unwrap());
                        assert!(dx < 1e-5 && dw < 1e-5, "{what}: gradient errors x {dx}, weight {dw}");
                    }
                }
            }
        }
        // conv(h ‖ c) = split: c's response once, h's per call.
        let conv = crate::layers::conv(40, 24, [1, 5], 1, &device);
        let (h, c) = (
            Tensor::<4>::random([2, 24, 7, 9], Distribution::Normal(0.0, 1.0), &device),
            Tensor::<4>::random([2, 16, 7, 9], Distribution::Normal(0.0, 1.0), &device),
        );
        let whole = burn.conv(&conv, Tensor::cat(vec![h.clone(), c.clone()], 1), Activation::Tanh);
        for ops in Ops::available(&device, DType::F32) {
            let split = ops.split(&[&conv], 24..40, c.clone());
            let err = max_scaled_error(ops.conv_split(&split, h.clone(), Activation::Tanh), whole.clone());
            assert!(err < 1e-5, "{:?} (training: {training}): split differs by {err}", ops.path());
        }
    }
}
