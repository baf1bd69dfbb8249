use std::path::PathBuf;

use anyhow::{Context, Result};
use ramdepth_apps::eval::{report_table, run_eval, EvalConfig, MetricsSet};
use ramdepth_apps::interchange::load_model_or_shipped;

#[derive(clap::Args)]
pub struct Args {
    /// Evaluation description (TOML), e.g. configs/eval/blendedmvs.toml.
    #[arg(long)]
    config: PathBuf,
    /// Weights: a checkpoint folder, .safetensors, .bpk or PyTorch .pth
    /// (default: the shipped model, models/photo.safetensors).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Backend, overriding the config: flex, ndarray or wgpu.
    #[arg(long)]
    device: Option<String>,
    /// Float precision of the features: f32 (default), bf16 or f16 (the
    /// weights stay f32).
    #[arg(long, default_value = "f32")]
    precision: String,
    /// Evaluate only the first N samples, overriding the config.
    #[arg(long)]
    max_samples: Option<usize>,
    /// A control: source images from another scene, cameras kept.
    #[arg(long)]
    foreign_sources: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

pub fn run(args: Args) -> Result<()> {
    let mut config = EvalConfig::from_file(&args.config)?;
    let device_from = if args.device.is_some() { "--device".to_string() } else { format!("the device of {}", args.config.display()) };
    if let Some(d) = args.device {
        config.device = d;
    }
    config.data.foreign_sources |= args.foreign_sources;
    if args.max_samples.is_some() {
        config.data.max_samples = args.max_samples;
    }
    let device = crate::weights::precision_device(&config.device, &args.precision).context(device_from)?;
    let expected = config.model.as_ref().map(|m| m.resolve()).transpose().with_context(|| format!("the [model] of {}", args.config.display()))?;
    let (model, _) = load_model_or_shipped(args.checkpoint.as_deref(), expected.as_ref(), &device).context("loading the weights")?;
    let name = crate::weights::weights_name(args.checkpoint.as_deref());
    println!(
        "evaluating {} ({} parameters) on {:?} `{}` at {}: {} sources by {}{}, {} iterations, {} metrics in {}",
        name,
        model.parameter_count(),
        config.data.kind,
        config.data.split,
        config.data.root.display(),
        config.sources(),
        config.sources_description(),
        if config.data.foreign_sources { ", images from another scene (foreign sources)" } else { "" },
        config.iterations(),
        match config.metrics() {
            MetricsSet::Depth => "depth",
            MetricsSet::Mvd => "depth and multi-view benchmark (mvd)",
        },
        config.unit()
    );
    let checkpoint = args.checkpoint.clone().unwrap_or_else(|| PathBuf::from(ramdepth_apps::interchange::SHIPPED_MODEL));
    let report = run_eval(&config, &model, &checkpoint, args.quiet).with_context(|| format!("evaluating {name}"))?;
    println!("\n{}", report_table(&report));
    println!("left out of the split: {}", report.left_out);
    if report.images_without_valid_pixels > 0 {
        println!("{} image(s) without a valid ground-truth pixel were left out", report.images_without_valid_pixels);
    }
    println!("{} images in {:.1} s; written {2}/metrics.json and {2}/metrics.csv", report.images.len(), report.seconds, config.run_dir().display());
    Ok(())
}
