use std::path::PathBuf;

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

pub fn run(args: Args) -> Result<(), String> {
    let expected = args
        .model
        .as_deref()
        .map(|m| ramdepth_model::RamDepthConfig::preset(m).ok_or(format!("--model: unknown preset `{m}` (expected tiny or paper)")))
        .transpose()?;
    let device = ramdepth_model::device_by_name("flex").map_err(|e| e.to_string())?;
    let (model, config) = load_model(&args.checkpoint, expected.as_ref(), &device).map_err(|e| e.to_string())?;
    for path in export(&model, &config, &args.out).map_err(|e| e.to_string())? {
        println!("written {}", path.display());
    }
    println!("{} parameters; PyTorch: model.load_state_dict(safetensors.torch.load_file(\"{}\"))", model.parameter_count(), args.out.display());
    Ok(())
}
