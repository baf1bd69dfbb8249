//! The matching bench's plane-stereo generator (`crates/train/benches/matching`), tested here because
//! `cargo test` does not run tests inside a bench target.

#[allow(dead_code)]
#[path = "../crates/train/benches/matching/plane_stereo.rs"]
mod generator;

use burn::tensor::{Device, Tensor};
use generator::PlaneStereo;
use ramdepth_model::geometry::{project, source_geometries, SCALE};

/// The model's own projection at the plane's depth lands every 1/8 cell
/// on the same texture in the source: the generator's geometry is what
/// the network is told.
#[test]
fn the_models_projection_at_the_true_depth_reads_the_same_texture() {
    let device = Device::flex();
    let gen = PlaneStereo::new(64, 96, 3);
    let (views, z) = gen.sample(5, &device);
    let (h, w) = (64 / SCALE, 96 / SCALE);
    let g = &source_geometries(&views.intrinsics, &views.poses, h, w)[0];
    let uv: Vec<f32> = project(Tensor::<4>::full([1, 1, h, w], z, &device), g).to_data().try_to_vec::<f32>().unwrap();
    let disparity = (0.5 * 96.0 / z as f64) / SCALE as f64;
    for p in 0..h * w {
        let (u, v) = ((p % w) as f64, (p / w) as f64);
        assert!((uv[2 * p] as f64 - (u - disparity)).abs() < 1e-4 && (uv[2 * p + 1] as f64 - v).abs() < 1e-4);
    }
    let reference: Vec<f32> = views.reference.to_data().try_to_vec::<f32>().unwrap();
    let source: Vec<f32> = views.sources.to_data().try_to_vec::<f32>().unwrap();
    let d = (0.5 * 96.0 / z as f64).round() as usize;
    // Integer part of the shift: source pixel x shows reference x + d (up to the fraction).
    let mismatch: f32 =
        (0..64 * (96 - d)).map(|i| (source[(i / (96 - d)) * 96 + i % (96 - d)] - reference[(i / (96 - d)) * 96 + i % (96 - d) + d]).abs()).sum::<f32>()
            / (64 * (96 - d)) as f32;
    let unrelated: f32 = (0..64 * 96).map(|i| (source[i] - reference[i]).abs()).sum::<f32>() / (64 * 96) as f32;
    assert!(mismatch < 0.3 * unrelated, "shifted {mismatch} vs unshifted {unrelated}");
}

#[test]
fn samples_depend_only_on_seed_and_index() {
    let device = Device::flex();
    let gen = PlaneStereo::new(16, 24, 1);
    let (a, za) = gen.sample(9, &device);
    let (b, zb) = gen.sample(9, &device);
    assert_eq!(za, zb);
    assert_eq!(a.sources.to_data(), b.sources.to_data());
    assert_ne!(gen.sample(10, &device).1, za);
    assert!((2.0..=8.0).contains(&za));
}
