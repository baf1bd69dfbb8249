use std::path::PathBuf;

use anyhow::{Context, Result};
use ramdepth_apps::interchange::{export, load_model};

#[derive(clap::Args)]
pub struct Args {
    /// Weights to export (or import): a checkpoint folder, .safetensors,
    /// .bpk or a PyTorch .pth state dict.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Target `.safetensors` (interchange naming, loadable by PyTorch
    /// `load_state_dict`); the burnpack record is written beside it as `.bpk`.
    #[arg(long)]
    out: PathBuf,
    /// Model preset, needed for weights that record no config (.pth):
    /// tiny or paper.
    #[arg(long)]
    model: Option<String>,
}

pub fn run(args: Args) -> Result<()> {
    let expected = args
        .model
        .as_deref()
        .map(|m| ramdepth_model::RamDepthConfig::preset(m).with_context(|| format!("--model: unknown preset `{m}` (expected tiny or paper)")))
        .transpose()?;
    let device = ramdepth_runtime::device_by_name("flex")?;
    let (model, config) = load_model(&args.checkpoint, expected.as_ref(), &device).context("loading the weights")?;
    for path in export(&model, &config, &args.out).context("exporting")? {
        println!("written {}", path.display());
    }
    println!("{} parameters; PyTorch: model.load_state_dict(safetensors.torch.load_file(\"{}\"))", model.parameter_count(), args.out.display());
    Ok(())
}
