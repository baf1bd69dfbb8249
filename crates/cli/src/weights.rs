//! Options shared by the commands that load weights.

use std::path::PathBuf;

use anyhow::{Context, Result};
use ramdepth_model::{RamDepth, RamDepthConfig};

#[derive(clap::Args)]
pub struct Weights {
    /// Weights: a checkpoint folder, .safetensors, .bpk or PyTorch .pth
    /// (default: the shipped model, models/photo.safetensors).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Model preset (tiny or paper), needed for weights that record no
    /// config (.pth) and checked against those that do.
    #[arg(long)]
    pub model: Option<String>,
    /// Backend: flex (default), ndarray or wgpu.
    #[arg(long, default_value = "flex")]
    pub device: String,
    /// Float precision of the features: f32 (default), bf16 or f16 (the
    /// weights stay f32; `ramdepth_model::precision`).
    #[arg(long, default_value = "f32")]
    pub precision: String,
}

impl Weights {
    pub fn load(&self) -> Result<(RamDepth, RamDepthConfig, burn::tensor::Device)> {
        let device = precision_device(&self.device, &self.precision)?;
        let expected = self
            .model
            .as_deref()
            .map(|m| RamDepthConfig::preset(m).with_context(|| format!("--model: unknown preset `{m}` (expected tiny or paper)")))
            .transpose()?;
        let (model, config) =
            ramdepth_apps::interchange::load_model_or_shipped(self.checkpoint.as_deref(), expected.as_ref(), &device).context("loading the weights")?;
        tracing::info!("weights: {}", self.name());
        Ok((model, config, device))
    }

    /// The weights' name for messages and reports.
    pub fn name(&self) -> String {
        weights_name(self.checkpoint.as_deref())
    }
}

/// A `--checkpoint` as messages and reports name it.
pub fn weights_name(checkpoint: Option<&std::path::Path>) -> String {
    checkpoint.map_or_else(|| format!("the shipped model ({})", ramdepth_apps::interchange::SHIPPED_MODEL), |p| p.display().to_string())
}

/// The device `name` computing in `precision`, with a warning where that
/// precision is slow there (bf16 on a CPU).
pub fn precision_device(name: &str, precision: &str) -> Result<burn::tensor::Device> {
    let device = ramdepth_runtime::device::device_with_precision(name, precision).with_context(|| format!("--device {name} --precision {precision}"))?;
    if let Some(note) = ramdepth_runtime::device::precision_note(name, precision) {
        tracing::warn!("{note}");
    }
    Ok(device)
}

/// "WxH" → (W, H), multiples of 8.
pub fn size(s: &str) -> Result<(usize, usize)> {
    let parse = |v: &str| v.parse::<usize>().ok();
    let (w, h) = s.split_once('x').and_then(|(w, h)| Some((parse(w)?, parse(h)?))).with_context(|| format!("size `{s}` is not WxH"))?;
    ramdepth_model::model::check_input_size(h, w).with_context(|| format!("size `{s}`"))?;
    Ok((w, h))
}

/// A count that must be at least 1 (sources, iterations, cycles, sizes).
pub fn at_least_one(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("expected at least 1".into()),
        Ok(v) => Ok(v),
        Err(e) => Err(e.to_string()),
    }
}
