//! `ramdepth bench`: the network's speed for BENCHMARKS.md ("Network
//! speed"), inference and one training step (forward, sequence loss,
//! backward, AdamW update) on random inputs.

use std::time::Instant;

use anyhow::{Context, Result};
use burn::module::Module;
use burn::optim::AdamWConfig;
use burn::tensor::{Device, Distribution, Tensor};
use ramdepth_model::ops::CorrelationChoice;
use ramdepth_model::{RamDepth, RamDepthConfig, Views};
use ramdepth_runtime::flops::forward_flops;
use ramdepth_train::replicas::{split, step_gradients, StepGradients};
use ramdepth_train::trainer::Batch;

#[derive(clap::Args)]
pub struct Args {
    /// Backend: flex (default), ndarray, wgpu.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Float precision: f32 (default), bf16 or f16.
    #[arg(long, default_value = "f32")]
    precision: String,
    /// Model preset: paper (default) or tiny.
    #[arg(long, default_value = "paper")]
    model: String,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 4)]
    sources: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 40)]
    iterations: usize,
    /// Timed repeats per measurement (the median is reported).
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 3)]
    repeats: usize,
    /// Correlations in inference: auto (the all-pairs volumes unless they
    /// would be over 1 GiB together), all-pairs or on-demand.
    #[arg(long, default_value = "auto", value_parser = parse_correlation)]
    correlation: CorrelationChoice,
    /// Inference sizes as HxW ("none" to skip).
    #[arg(long, value_delimiter = ',', default_value = "384x512,576x768")]
    inference: Vec<String>,
    /// Training-step size as HxW ("none" to skip).
    #[arg(long, default_value = "256x320")]
    train: String,
    /// Time the training step data-parallel on this many devices from
    /// `--device` on (cuda:0, cuda:1, …; on a CPU backend, replicas of the
    /// one device), one sample each, as `train.devices` trains.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 1)]
    devices: usize,
}

fn size(s: &str) -> Result<(usize, usize)> {
    let parse = |v: &str| v.parse::<usize>().ok();
    let (h, w) = s.split_once('x').and_then(|(h, w)| Some((parse(h)?, parse(w)?))).with_context(|| format!("size `{s}` is not HxW"))?;
    ramdepth_model::model::check_input_size(h, w).with_context(|| format!("size `{s}`"))?;
    Ok((h, w))
}

fn print(r: &BenchResult) {
    println!("| {} | {:.2} s | {:.1} GFLOP/s | {:.2} GiB |", r.name, r.seconds, r.gflops_per_s, r.peak_gib);
}

fn parse_correlation(s: &str) -> std::result::Result<CorrelationChoice, String> {
    match s {
        "auto" => Ok(CorrelationChoice::Auto),
        "all-pairs" => Ok(CorrelationChoice::AllPairs),
        "on-demand" => Ok(CorrelationChoice::OnDemand),
        other => Err(format!("`{other}`: expected auto, all-pairs or on-demand")),
    }
}

pub fn run(args: Args) -> Result<()> {
    let device = ramdepth_runtime::device::device_with_precision(&args.device, &args.precision)
        .with_context(|| format!("--device {} --precision {}", args.device, args.precision))?;
    let config = RamDepthConfig::preset(&args.model).with_context(|| format!("unknown model preset `{}`", args.model))?;
    println!(
        "model {}, device {} ({}), median of {} runs; operations: {}",
        args.model,
        args.device,
        args.precision,
        args.repeats,
        ramdepth_model::ops::path_note(&device)
    );
    if let Some(note) = ramdepth_runtime::device::precision_note(&args.device, &args.precision) {
        println!("note: {note}");
    }
    println!("| measurement | time | achieved | peak RSS |");
    println!("|---|---|---|---|");
    for s in args.inference.iter().filter(|s| *s != "none") {
        print(&bench_inference(&config, &device, args.sources, args.iterations, size(s)?, args.repeats, args.correlation));
    }
    if args.train != "none" {
        let name = ramdepth_runtime::device::DeviceName::parse(&args.device)?;
        let mut devices = vec![device.clone()];
        for i in 1..args.devices {
            let other = name.offset(i);
            devices.push(
                ramdepth_runtime::device::device_with_precision(&other, &args.precision).with_context(|| format!("--devices {}: {other}", args.devices))?,
            );
        }
        print(&bench_train_step(&config, &devices, args.sources, args.iterations, size(&args.train)?, args.repeats)?);
    }
    Ok(())
}

/// One measured configuration.
#[derive(Clone, Debug)]
struct BenchResult {
    name: String,
    /// Median wall-clock seconds over the timed repeats.
    seconds: f64,
    gflops_per_s: f64,
    /// Peak resident memory of the process during the measurement, GiB.
    peak_gib: f64,
}

/// Resets the kernel's peak-RSS counter (Linux); harmless elsewhere.
fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident set size since the last reset, GiB (Linux `VmHWM`).
fn peak_gib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map(|kb| kb / (1024.0 * 1024.0))
        .unwrap_or(f64::NAN)
}

/// The median time of `times` against `flops`, with the peak since the
/// last [`reset_peak`].
fn result(name: String, mut times: Vec<f64>, flops: f64) -> BenchResult {
    times.sort_by(f64::total_cmp);
    let seconds = times[times.len() / 2];
    BenchResult { name, seconds, gflops_per_s: flops / seconds / 1e9, peak_gib: peak_gib() }
}

/// Inference with `iterations` updates, upsampling only the last.
fn bench_inference(
    config: &RamDepthConfig,
    device: &Device,
    sources: usize,
    iterations: usize,
    (height, width): (usize, usize),
    repeats: usize,
    correlation: CorrelationChoice,
) -> BenchResult {
    let model = config.init(device);
    let views = Views::random(sources, height, width, device);
    let ops = ramdepth_model::Ops::for_device(device).with_correlation(correlation);
    let infer = |iterations| model.forward_with(&views, iterations, ramdepth_model::Upsampling::LastOnly, &ops).depth().into_data();
    // Warm-up: first-use allocations and kernel selection.
    let _ = infer(1);
    reset_peak();
    let times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let start = Instant::now();
            let _ = infer(iterations);
            start.elapsed().as_secs_f64()
        })
        .collect();
    let flops = forward_flops(config, height, width, sources, iterations, 1) as f64;
    let read =
        if ramdepth_model::correlation::reads_on_demand(&ops, 1, sources, height / 8, width / 8) { "correlations on demand" } else { "all-pairs volume" };
    result(format!("inference {height}×{width}, {sources} sources, {iterations} iterations, {read}"), times, flops)
}

/// One training step, on one device or data-parallel on several (one
/// sample each). GFLOP/s counts the backward as twice the forward.
fn bench_train_step(
    config: &RamDepthConfig,
    devices: &[Device],
    sources: usize,
    iterations: usize,
    (height, width): (usize, usize),
    repeats: usize,
) -> Result<BenchResult> {
    let devices: Vec<Device> = devices.iter().map(|d| d.clone().autodiff()).collect();
    let device = &devices[0];
    let n = devices.len();
    let mut model = config.init(device);
    let mut optim = AdamWConfig::new().with_weight_decay(1e-5).init();
    let one = Views::random(sources, height, width, device);
    let views = Views {
        reference: Tensor::cat(vec![one.reference; n], 0),
        sources: Tensor::cat(vec![one.sources; n], 0),
        intrinsics: Tensor::cat(vec![one.intrinsics; n], 0),
        poses: Tensor::cat(vec![one.poses; n], 0),
        cameras: None,
    };
    let gt = Tensor::<4>::random([n, 1, height, width], Distribution::Uniform(1.0, 5.0), device);
    let mut step = |model: RamDepth| -> Result<RamDepth> {
        let batch = Batch { views: views.clone(), gt: gt.clone() };
        let StepGradients { grads, .. } = step_gradients(&model, split(batch, &devices)?, &devices, iterations, 0.8)?;
        Ok(optim.step(1e-4, model, grads))
    };
    model = step(model)?;
    reset_peak();
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let start = Instant::now();
        model = step(model)?;
        let _ = model.valid().update.head1.bias.as_ref().map(|b| b.val().into_data());
        times.push(start.elapsed().as_secs_f64());
    }
    let flops = 3.0 * n as f64 * forward_flops(config, height, width, sources, iterations, iterations) as f64;
    let on = if n > 1 { format!(", {n} devices × 1 sample") } else { String::new() };
    Ok(result(format!("training step {height}×{width}, {sources} sources, {iterations} iterations{on}"), times, flops))
}
