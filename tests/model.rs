//! Analytic checks of the model that do not use the parity fixture:
//! geometry, parameter counts, range agnosticism at the interface.

use burn::module::Module;
use burn::tensor::{DType, Device, Distribution, Tensor, TensorData};
use ramdepth_model::correlation::CorrelationVolume;
use ramdepth_model::geometry::{project, source_geometries, INVALID_COORD};
use ramdepth_model::{Ops, RamDepthConfig, Views};
use ramdepth_tests::host;

fn device() -> Device {
    Device::flex()
}

/// K at input resolution for an `w × h` image.
fn intrinsics(fx: f32, fy: f32, cx: f32, cy: f32) -> [f32; 9] {
    [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
}

fn pose(t: [f32; 3]) -> [f32; 16] {
    [1.0, 0.0, 0.0, t[0], 0.0, 1.0, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0]
}

fn stack(mats: &[&[f32]], shape: [usize; 4], device: &Device) -> Tensor<4> {
    let data: Vec<f32> = mats.iter().flat_map(|m| m.iter().copied()).collect();
    Tensor::from_data(TensorData::new(data, shape), device)
}

fn uv_after_projection(depth: f32, t: [f32; 3], h: usize, w: usize) -> Vec<f32> {
    let d = device();
    let k = intrinsics(80.0, 72.0, 47.5, 31.5);
    let ks = stack(&[&k, &k], [1, 2, 3, 3], &d);
    let ps = stack(&[&pose(t)], [1, 1, 4, 4], &d);
    let g = source_geometries(&ks, &ps, h, w);
    host(&project(Tensor::full([1, 1, h, w], depth, &d), &g[0]))
}

#[test]
fn identity_pose_maps_every_pixel_to_itself() {
    let (h, w) = (8, 12);
    for depth in [1e-3, 0.5, 7.0, 1e4] {
        let uv = uv_after_projection(depth, [0.0; 3], h, w);
        for v in 0..h {
            for u in 0..w {
                let p = 2 * (v * w + u);
                assert!(
                    (uv[p] - u as f32).abs() < 1e-4 && (uv[p + 1] - v as f32).abs() < 1e-4,
                    "depth {depth}: pixel ({u},{v}) went to ({}, {})",
                    uv[p],
                    uv[p + 1]
                );
            }
        }
    }
}

#[test]
fn fronto_parallel_plane_under_translation_lands_on_the_analytic_pixel() {
    // A plane at depth Z seen by a camera moved by t: u' = (u·Z + fx·tx + cx·tz) / (Z + tz)
    // in 1/8 pixels, with fx, cx, fy, cy divided by 8.
    let (h, w) = (8, 12);
    let (fx, fy, cx, cy) = (80.0 / 8.0, 72.0 / 8.0, 47.5 / 8.0, 31.5 / 8.0);
    let z = 3.0f32;
    let t = [0.3f32, -0.2, 0.5];
    let uv = uv_after_projection(z, t, h, w);
    for v in 0..h {
        for u in 0..w {
            let x = (u as f32 - cx) / fx * z + t[0];
            let y = (v as f32 - cy) / fy * z + t[1];
            let zz = z + t[2];
            let (eu, ev) = (fx * x / zz + cx, fy * y / zz + cy);
            let p = 2 * (v * w + u);
            assert!((uv[p] - eu).abs() < 1e-4 && (uv[p + 1] - ev).abs() < 1e-4, "({u},{v}): got ({}, {}), expected ({eu}, {ev})", uv[p], uv[p + 1]);
        }
    }
}

#[test]
fn points_behind_the_source_are_invalid_and_read_zero_correlation() {
    let (h, w) = (8, 12);
    let d = device();
    // The source sits 2Z in front of the reference, looking the same way:
    // the plane at Z is behind it.
    let uv = uv_after_projection(2.0, [0.0, 0.0, -4.0], h, w);
    assert!(uv.iter().all(|&c| c == INVALID_COORD), "every point must be marked invalid");
    let f0 = Tensor::<4>::random([1, 16, h, w], Distribution::Normal(0.0, 1.0), &d);
    let f1 = Tensor::<4>::random([1, 16, h, w], Distribution::Normal(0.0, 1.0), &d);
    let volume = CorrelationVolume::new(f0, f1);
    let coords = Tensor::from_data(TensorData::new(uv, [1, h, w, 2]), &d);
    let offsets = Tensor::<4>::random([1, 162, h, w], Distribution::Normal(0.0, 3.0), &d);
    for ops in Ops::available(&d, DType::F32) {
        let corr = volume.lookup(coords.clone(), Some(offsets.clone()), 4, &ops);
        assert_eq!(corr.dims(), [1, 81, h, w]);
        assert!(host(&corr).iter().all(|&c| c == 0.0), "{:?}: invalid points must read zero correlation", ops.path());
    }
}

#[test]
fn lookup_at_integer_coordinates_reads_the_volume() {
    // With no offsets, sample z = 9·iy + ix at pixel (u + ix − 4, v + iy − 4)
    // equals C[p, q] exactly where q is on the grid and 0 outside.
    let (h, w, f) = (8, 12, 16);
    let d = device();
    let f0 = Tensor::<4>::random([1, f, h, w], Distribution::Normal(0.0, 1.0), &d);
    let f1 = Tensor::<4>::random([1, f, h, w], Distribution::Normal(0.0, 1.0), &d);
    let a = host(&f0);
    let b = host(&f1);
    let volume = CorrelationVolume::new(f0, f1);
    let uv = uv_after_projection(1.0, [0.0; 3], h, w);
    let coords = Tensor::from_data(TensorData::new(uv, [1, h, w, 2]), &d);
    for ops in Ops::available(&d, DType::F32) {
        let corr = host(&volume.lookup(coords.clone(), None, 4, &ops));
        for (v, u) in [(0usize, 0usize), (3, 5), (7, 11)] {
            for z in 0..81 {
                let (qx, qy) = (u as i64 + (z % 9) as i64 - 4, v as i64 + (z / 9) as i64 - 4);
                let expected = if (0..w as i64).contains(&qx) && (0..h as i64).contains(&qy) {
                    let q = qy as usize * w + qx as usize;
                    (0..f).map(|c| a[c * h * w + v * w + u] * b[c * h * w + q]).sum::<f32>() / (f as f32).sqrt()
                } else {
                    0.0
                };
                let got = corr[z * h * w + v * w + u];
                assert!((got - expected).abs() < 1e-4, "{:?}: pixel ({u},{v}) sample {z}: {got} vs {expected}", ops.path());
            }
        }
    }
}

#[test]
fn parameter_counts_match_the_spec() {
    let d = device();
    assert_eq!(RamDepthConfig::tiny().init(&d).parameter_count(), 159_210);
    assert_eq!(RamDepthConfig::paper().init(&d).parameter_count(), 7_892_130);
}

#[test]
fn flop_count_matches_the_published_work() {
    // docs/model.md ("Cost") gives 0.95 TFLOP (384×512) and 2.2 TFLOP
    // (576×768) for 4 sources and 40 iterations.
    let paper = RamDepthConfig::paper();
    let small = ramdepth_runtime::flops::forward_flops(&paper, 384, 512, 4, 40, 1) as f64 / 1e12;
    let large = ramdepth_runtime::flops::forward_flops(&paper, 576, 768, 4, 40, 1) as f64 / 1e12;
    assert!((small - 0.95).abs() < 0.01, "{small}");
    assert!((large - 2.2).abs() < 0.01, "{large}");
}

fn random_views(n: usize, h: usize, w: usize, scale: f32, d: &Device) -> Views {
    let k = intrinsics(60.0, 60.0, w as f32 / 2.0 - 0.5, h as f32 / 2.0 - 0.5);
    let ks: Vec<&[f32]> = (0..=n).map(|_| &k[..]).collect();
    let poses: Vec<[f32; 16]> = (0..n).map(|i| pose([0.2 * scale * (i as f32 + 1.0), -0.05 * scale, 0.03 * scale * i as f32])).collect();
    let ps: Vec<&[f32]> = poses.iter().map(|p| &p[..]).collect();
    let seeded = |seed: u64, shape: [usize; 4]| {
        let mut state = seed;
        let data: Vec<f32> = (0..shape.iter().product::<usize>())
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect();
        Tensor::<4>::from_data(TensorData::new(data, shape), d)
    };
    Views {
        reference: seeded(1, [1, 3, h, w]),
        sources: seeded(2, [1, n * 3, h, w]).reshape([1, n, 3, h, w]),
        intrinsics: stack(&ks, [1, n + 1, 3, 3], d),
        poses: stack(&ps, [1, n, 4, 4], d),
        cameras: None,
    }
}

#[test]
fn pose_normalisation_makes_depth_equivariant_to_scale() {
    let d = device();
    let model = RamDepthConfig::tiny().init(&d);
    let base = host(&model.infer_normalized(&random_views(2, 32, 48, 1.0, &d), 6).depth());
    for k in [1e-2f32, 0.3, 10.0, 1e3] {
        let scaled = host(&model.infer_normalized(&random_views(2, 32, 48, k, &d), 6).depth());
        for (a, b) in scaled.iter().zip(&base) {
            let rel = (a - k * b).abs() / (k * b).abs().max(1e-6 * k);
            assert!(rel < 1e-4, "k = {k}: {a} vs {}", k * b);
        }
    }
}

#[test]
fn ablations_build_and_run() {
    let d = device();
    let views = random_views(2, 32, 48, 1.0, &d);
    let cfg = RamDepthConfig::tiny().with_deformable(false).with_convex_upsampling(false);
    let model = cfg.init(&d);
    assert!(model.offsets.is_none() && model.upsample.is_none());
    // Without Θ and the convex mask, the tiny model loses exactly those weights.
    let full = RamDepthConfig::tiny().init(&d);
    let removed = full.offsets.as_ref().unwrap().num_params() + full.upsample.as_ref().unwrap().num_params();
    assert_eq!(model.num_params(), full.num_params() - removed);
    let p = model.infer(&views, 4);
    assert_eq!(p.depth().dims(), [1, 1, 32, 48]);
    assert!(host(&p.depth()).iter().all(|v| v.is_finite()));
}

#[test]
fn initial_step_sets_the_depth_head_bias_of_a_fresh_model() {
    let d = device();
    let model = RamDepthConfig::tiny().with_initial_step(Some(5.0)).init(&d);
    let bias = host(&model.update.head1.bias.as_ref().unwrap().val());
    assert_eq!(bias, vec![5.0]);
    // The first depth step is then positive everywhere the random weights
    // do not outweigh it: lookups land in front of the cameras.
    let depth = host(&model.infer(&random_views(2, 32, 48, 1.0, &d), 1).depth());
    let mean = depth.iter().sum::<f32>() / depth.len() as f32;
    assert!(mean > 2.5 && depth.iter().filter(|v| **v > 0.0).count() > depth.len() * 9 / 10, "mean first depth {mean}");
    // Left out, burn's random initialisation stays.
    let fresh = RamDepthConfig::tiny().init(&d);
    assert!(host(&fresh.update.head1.bias.as_ref().unwrap().val())[0].abs() < 1.0);
}

/// A whole forward with correlations read on demand equals one through the
/// all-pairs volume: every iteration's depth within 1e-4 relative (the same
/// sums in another order, carried through six iterations), and the
/// keyframe scores, on burn's path and the fastest one, with the window in
/// image axes and along the epipolar line.
#[test]
fn a_forward_on_demand_equals_one_through_the_volume() {
    use ramdepth_model::ops::CorrelationChoice;
    use ramdepth_model::window::Window;
    let device = Device::flex();
    let views = Views::random(2, 48, 64, &device);
    for window in [Window::Image, Window::Epipolar] {
        let model = RamDepthConfig { window: Some(window), ..RamDepthConfig::tiny() }.init(&device);
        for ops in [Ops::new(&device, DType::F32, ramdepth_model::Path::Burn).unwrap(), Ops::for_device(&device)] {
            let run = |choice| model.forward_with(&views, 6, ramdepth_model::Upsampling::EveryIteration, &ops.clone().with_correlation(choice));
            let (volume, on_demand) = (run(CorrelationChoice::AllPairs), run(CorrelationChoice::OnDemand));
            for (i, (a, b)) in volume.depths.iter().zip(&on_demand.depths).enumerate() {
                let (a, b) = (host(a), host(b));
                let scale = a.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1e-6);
                let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max) / scale;
                assert!(err < 1e-4, "{window:?}, {:?}, iteration {i}: depths differ by {err} relative", ops.path());
            }
            let (sa, sb) = (host(&volume.scores), host(&on_demand.scores));
            assert!(sa.iter().zip(&sb).all(|(x, y)| (x - y).abs() <= 1e-4 * x.abs().max(1.0)), "{window:?}: scores {sa:?} vs {sb:?}");
        }
    }
}

/// The geometry from host copies of the cameras (what the loader hands a
/// training step, so that its forward reads nothing back from the device)
/// is the geometry read from the tensors, to the bit, and so is the
/// forward's depth.
#[test]
fn host_cameras_give_the_geometry_of_the_tensors() {
    use ramdepth_model::geometry::{source_geometries, source_geometries_host};
    use ramdepth_model::Cameras;
    let device = Device::flex();
    let views = Views::random(3, 64, 96, &device);
    let host = |t: &burn::tensor::Tensor<4>| t.clone().try_to_vec_as::<f32>().unwrap();
    let cameras = Cameras { intrinsics: host(&views.intrinsics), poses: host(&views.poses) };
    let (h, w) = (64 / 8, 96 / 8);
    let read = source_geometries(&views.intrinsics, &views.poses, h, w);
    let given = source_geometries_host(&cameras.intrinsics, &cameras.poses, [1, 3], h, w, &device);
    let values = |t: burn::tensor::Tensor<3>| t.try_to_vec_as::<f32>().unwrap();
    for (a, b) in read.into_iter().zip(given) {
        assert_eq!(values(a.rays), values(b.rays));
        assert_eq!(values(a.translation), values(b.translation));
        assert_eq!(values(a.intrinsics), values(b.intrinsics));
    }
    let model = RamDepthConfig::tiny().init(&device);
    let with_host = Views { cameras: Some(cameras), ..views.clone() };
    let depth = |v: &Views| model.infer(v, 4).depth().try_to_vec_as::<f32>().unwrap();
    assert_eq!(depth(&views), depth(&with_host));
}
