use anyhow::{Context, Result};
use burn::tensor::{Tensor, TensorData};
use ramdepth_model::{RamDepthConfig, Views};
use ramdepth_runtime::device_by_name;

#[derive(clap::Args)]
pub struct Args {
    /// Backend: flex (default), ndarray, wgpu.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Model preset: tiny or paper.
    #[arg(long, default_value = "tiny")]
    model: String,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 4)]
    sources: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 20)]
    iterations: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 128)]
    height: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 160)]
    width: usize,
    /// Seed of the random weights: the same seed prints the same numbers.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// A procedural texture on a fronto-parallel plane at depth 2, seen by
/// sources translated sideways: source i is the reference shifted by
/// fx·tₓ/Z pixels.
fn generated_views(args: &Args, device: &burn::tensor::Device) -> Views {
    let (h, w, n) = (args.height, args.width, args.sources);
    let (f, z) = (0.8 * w as f32, 2.0f32);
    let texture = |x: f32, y: f32, c: usize| {
        let c = c as f32;
        ((x * 0.37 + c).sin() * (y * 0.23 - c).cos() + (x * 0.11 + y * 0.17 + c).sin()) * 0.8
    };
    let image =
        |shift: f32| -> Vec<f32> { (0..3).flat_map(|c| (0..h).flat_map(move |y| (0..w).map(move |x| texture(x as f32 + shift, y as f32, c)))).collect() };
    let baselines: Vec<f32> = (0..n).map(|i| 0.05 * (i as f32 + 1.0) * if i % 2 == 0 { 1.0 } else { -1.0 }).collect();
    let k = [f, 0.0, w as f32 / 2.0, 0.0, f, h as f32 / 2.0, 0.0, 0.0, 1.0];
    let sources: Vec<f32> = baselines.iter().flat_map(|&b| image(-f * b / z)).collect();
    let poses: Vec<f32> = baselines.iter().flat_map(|&b| [1.0, 0.0, 0.0, b, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]).collect();
    Views {
        reference: Tensor::from_data(TensorData::new(image(0.0), [1, 3, h, w]), device),
        sources: Tensor::from_data(TensorData::new(sources, [1, n, 3, h, w]), device),
        intrinsics: Tensor::from_data(TensorData::new(k.repeat(n + 1), [1, n + 1, 3, 3]), device),
        poses: Tensor::from_data(TensorData::new(poses, [1, n, 4, 4]), device),
        cameras: None,
    }
}

pub fn run(args: Args) -> Result<()> {
    let device = device_by_name(&args.device).with_context(|| format!("--device {}", args.device))?;
    ramdepth_model::model::check_input_size(args.height, args.width).with_context(|| format!("--height {} --width {}", args.height, args.width))?;
    let config = RamDepthConfig::preset(&args.model).with_context(|| format!("unknown model preset `{}`", args.model))?;
    device.seed(args.seed);
    let model = config.init(&device);
    let views = generated_views(&args, &device);
    let start = std::time::Instant::now();
    let prediction = model.infer_normalized(&views, args.iterations);
    let depth = prediction.depth().try_to_vec_as::<f32>().context("reading the predicted depth")?;
    let elapsed = start.elapsed().as_secs_f64();
    let (min, max) = depth.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let mean = depth.iter().sum::<f32>() / depth.len() as f32;
    println!("UNTRAINED {} model (random weights): these numbers show the pipeline runs, not what it has learnt.", args.model);
    println!("input: {}×{}, {} sources, {} iterations, device {}", args.width, args.height, args.sources, args.iterations, args.device);
    println!("true depth of the generated plane: 2.0");
    println!("predicted depth: min {min:.4}  mean {mean:.4}  max {max:.4}   ({elapsed:.2} s)");
    let scores = prediction.scores.try_to_vec_as::<f32>().context("reading the keyframe scores")?;
    println!("keyframe ranking (best first):");
    for (rank, i) in prediction.ranking()[0].iter().enumerate() {
        println!("  {}. source {i}  score {:.5}", rank + 1, scores[*i]);
    }
    if max <= 0.0 && scores.iter().all(|&s| s == 0.0) {
        // Points at a depth that is not positive project behind every
        // source: their lookups read zero correlation (SPEC).
        println!("(all zero: the untrained depth is not positive, so the lookups fell behind the sources)");
    }
    Ok(())
}
