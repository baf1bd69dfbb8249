use ramdepth_model::RamDepthConfig;
use ramdepth_train::bench::{bench_inference, bench_train_step, BenchResult};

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
    #[arg(long, default_value_t = 4)]
    sources: usize,
    #[arg(long, default_value_t = 40)]
    iterations: usize,
    /// Timed repeats per measurement (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Inference sizes as HxW ("none" to skip).
    #[arg(long, value_delimiter = ',', default_value = "384x512,576x768")]
    inference: Vec<String>,
    /// Training-step size as HxW ("none" to skip).
    #[arg(long, default_value = "256x320")]
    train: String,
}

fn size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s.split_once('x').ok_or(format!("size `{s}` is not HxW"))?;
    let p = |v: &str| v.parse::<usize>().map_err(|_| format!("size `{s}` is not HxW"));
    let (h, w) = (p(h)?, p(w)?);
    ramdepth_model::model::check_input_size(h, w).map_err(|e| e.to_string())?;
    Ok((h, w))
}

fn print(r: &BenchResult) {
    println!("| {} | {:.2} s | {:.1} GFLOP/s | {:.2} GiB |", r.name, r.seconds, r.gflops_per_s, r.peak_gib);
}

pub fn run(args: Args) -> Result<(), String> {
    let device = ramdepth_model::device::device_with_precision(&args.device, &args.precision).map_err(|e| e.to_string())?;
    let config = RamDepthConfig::preset(&args.model).ok_or(format!("unknown model preset `{}`", args.model))?;
    println!(
        "model {}, device {} ({}), median of {} runs; convolutions: {}",
        args.model,
        args.device,
        args.precision,
        args.repeats,
        ramdepth_model::ops::onednn_status()
    );
    println!("| measurement | time | achieved | peak RSS |");
    println!("|---|---|---|---|");
    for s in args.inference.iter().filter(|s| *s != "none") {
        print(&bench_inference(&config, &device, args.sources, args.iterations, size(s)?, args.repeats));
    }
    if args.train != "none" {
        print(&bench_train_step(&config, &device, args.sources, args.iterations, size(&args.train)?, args.repeats));
    }
    Ok(())
}
