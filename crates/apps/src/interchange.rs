//! Weights in and out of ramdepth: checkpoint folders, interchange
//! safetensors (PyTorch state-dict names, loadable by `load_state_dict`),
//! burnpack records and PyTorch `.pth` / `.pt` state dicts.
//!
//! Exports record the model config in the file's metadata (safetensors
//! `__metadata__`, burnpack metadata), so importing into another config is
//! refused with the differing field named; a file without it (one written
//! by PyTorch) is checked key by key and shape by shape instead.

use std::path::{Path, PathBuf};

use burn::store::{BurnpackStore, ModuleSnapshot, PytorchStore};
use burn::tensor::Device;
use ramdepth_model::{RamDepth, RamDepthConfig};

use ramdepth_train::checkpoint;
use ramdepth_train::TrainError;

use crate::error::AppError;

/// Metadata key holding the model config (JSON) in exported files.
pub const CONFIG_KEY: &str = "ramdepth.model_config";

/// What a weights path holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightsKind {
    /// A checkpoint folder of `ramdepth train` (`model.bpk`, `model_config.json`, …).
    Checkpoint,
    /// Interchange safetensors.
    Safetensors,
    /// burn's burnpack record.
    Burnpack,
    /// A PyTorch pickle (`torch.save(model.state_dict())`).
    Pytorch,
}

/// Recognises a weights path by its layout or extension.
pub fn weights_kind(path: &Path) -> Result<WeightsKind, AppError> {
    if !path.exists() {
        return Err(AppError::NoWeights { path: path.to_path_buf() });
    }
    if path.is_dir() {
        return if path.join("model.bpk").is_file() { Ok(WeightsKind::Checkpoint) } else { Err(AppError::NotACheckpoint { path: path.to_path_buf() }) };
    }
    match path.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "safetensors" => Ok(WeightsKind::Safetensors),
        "bpk" | "burnpack" => Ok(WeightsKind::Burnpack),
        "pth" | "pt" => Ok(WeightsKind::Pytorch),
        other => Err(AppError::UnknownWeightsFormat { path: path.to_path_buf(), extension: other.to_string() }),
    }
}

/// The model config stored with the weights, if the format records one.
pub fn recorded_config(path: &Path) -> Result<Option<RamDepthConfig>, AppError> {
    let json = match weights_kind(path)? {
        WeightsKind::Checkpoint => return Ok(Some(checkpoint::checkpoint_model_config(path)?)),
        WeightsKind::Pytorch => return Ok(None),
        WeightsKind::Safetensors => return safetensors_config(&std::fs::read(path).map_err(AppError::io("reading", path))?, path),
        WeightsKind::Burnpack => {
            let reader = burn::store::burn_pack::Reader::from_file_exact(path).map_err(|source| AppError::NotBurnpack { path: path.to_path_buf(), source })?;
            reader.metadata().get(CONFIG_KEY).cloned()
        }
    };
    parse_config(json, path)
}

/// The model config recorded in a safetensors file's metadata, if any.
fn safetensors_config(bytes: &[u8], path: &Path) -> Result<Option<RamDepthConfig>, AppError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|source| AppError::NotSafetensors { path: path.to_path_buf(), source })?;
    parse_config(meta.metadata().as_ref().and_then(|m| m.get(CONFIG_KEY).cloned()), path)
}

fn parse_config(json: Option<String>, path: &Path) -> Result<Option<RamDepthConfig>, AppError> {
    json.map(|j| serde_json::from_str(&j).map_err(|source| AppError::RecordedConfig { path: path.to_path_buf(), source })).transpose()
}

/// The config weights are loaded with: the recorded one, checked against
/// `expected` when both exist; a file that records none needs `expected`.
fn resolve_config(recorded: Option<RamDepthConfig>, expected: Option<&RamDepthConfig>, path: &Path) -> Result<RamDepthConfig, AppError> {
    match (recorded, expected) {
        (Some(found), Some(want)) => match checkpoint::config_mismatch(&found, want) {
            Some(difference) => Err(TrainError::ConfigMismatch { path: path.to_path_buf(), difference }.into()),
            None => Ok(found),
        },
        (Some(found), None) => Ok(found),
        (None, Some(want)) => Ok(want.clone()),
        (None, None) => Err(AppError::NoRecordedConfig { path: path.to_path_buf() }),
    }
}

/// Where the shipped model lives in the repository: `configs/photo.toml`
/// then `configs/photo_384.toml` trained it, and `models/README.md` says
/// how and what it scores. The commands that load weights take it when
/// given none.
pub const SHIPPED_MODEL: &str = "models/photo.safetensors";

/// The longest side `predict` scales photos down to for the shipped model
/// by default. Trained last at 384×288, on photo-textured scenes of its
/// generator its error is flat from 512 to 768 pixels (relative MAE 0.082
/// at 192, 0.045 at 384, 0.040 at 512, 0.038 at 640, 0.042 at 768); 512 is
/// the smallest size within 5 % of the best (BENCHMARKS.md, "The shipped
/// model on real photographs").
pub const SHIPPED_MAX_SIDE: usize = 512;

/// The shipped model's bytes, built into the binary so that it needs no
/// file at run time (160 k parameters: 0.6 MB).
static SHIPPED_BYTES: &[u8] = include_bytes!("../../../models/photo.safetensors");

/// Loads the shipped model ([`SHIPPED_MODEL`]), checked against
/// `expected` as any recorded config is.
pub fn load_shipped(expected: Option<&RamDepthConfig>, device: &Device) -> Result<(RamDepth, RamDepthConfig), AppError> {
    let path = Path::new(SHIPPED_MODEL);
    let config = resolve_config(safetensors_config(SHIPPED_BYTES, path)?, expected, path)?;
    let mut model = config.init(device);
    ramdepth_model::weights::load_safetensors_bytes(&mut model, SHIPPED_BYTES.to_vec(), SHIPPED_MODEL)?;
    Ok((model, config))
}

/// Weights at `path`, or the shipped model where there is none.
pub fn load_model_or_shipped(path: Option<&Path>, expected: Option<&RamDepthConfig>, device: &Device) -> Result<(RamDepth, RamDepthConfig), AppError> {
    match path {
        Some(p) => load_model(p, expected, device),
        None => load_shipped(expected, device),
    }
}

/// Loads weights of any [`WeightsKind`]. The config is the recorded one,
/// checked against `expected` when both exist; a file that records none
/// needs `expected`.
pub fn load_model(path: &Path, expected: Option<&RamDepthConfig>, device: &Device) -> Result<(RamDepth, RamDepthConfig), AppError> {
    let kind = weights_kind(path)?;
    let config = resolve_config(recorded_config(path)?, expected, path)?;
    let mut model = config.init(device);
    match kind {
        WeightsKind::Checkpoint => model = checkpoint::load_checkpoint_model(path, &config, device)?,
        WeightsKind::Safetensors => ramdepth_model::load_safetensors(&mut model, path, "")?,
        WeightsKind::Burnpack => {
            let mut store = BurnpackStore::from_file(path).auto_extension(false).allow_partial(true).validate(false);
            let result = model.load_from(&mut store).map_err(|source| AppError::LoadBurnpack { path: path.to_path_buf(), source })?;
            check_applied(path, &model, result)?;
        }
        WeightsKind::Pytorch => model = load_pytorch(path, model)?,
    }
    // A file's weights keep their stored type; the model's are f32.
    Ok((ramdepth_model::precision::master_weights(model), config))
}

/// A PyTorch state dict, either saved bare or under a conventional key.
fn load_pytorch(path: &Path, model: RamDepth) -> Result<RamDepth, AppError> {
    let mut last = None;
    for key in [None, Some("state_dict"), Some("model_state_dict"), Some("model")] {
        let mut candidate = model.clone();
        let mut store = PytorchStore::from_file(path).allow_partial(true).validate(false).map_indices_contiguous(false);
        if let Some(k) = key {
            store = store.with_top_level_key(k);
        }
        let Ok(result) = candidate.load_from(&mut store) else { continue };
        if result.applied.is_empty() {
            continue;
        }
        match check_applied(path, &candidate, result) {
            Ok(()) => return Ok(candidate),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| AppError::NoStateDict { path: path.to_path_buf() }))
}

/// Turns a partial application into an error naming the first bad key
/// ([`ramdepth_model::weights::check_applied`]).
fn check_applied(path: &Path, model: &RamDepth, result: burn::store::ApplyResult) -> Result<(), AppError> {
    Ok(ramdepth_model::weights::check_applied(model, result, path.display().to_string())?)
}

/// Writes `out` (`.safetensors`, interchange naming) and the burnpack
/// record beside it (same stem, `.bpk`), both with the config recorded.
pub fn export(model: &RamDepth, config: &RamDepthConfig, out: &Path) -> Result<Vec<PathBuf>, AppError> {
    if out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(AppError::ExportTarget { path: out.to_path_buf() });
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(AppError::io("creating", dir))?;
    }
    let json = serde_json::to_string(config).expect("config serialises");
    let mut st = burn::store::SafetensorsStore::from_file(out).overwrite(true).metadata(CONFIG_KEY, json.clone());
    model.save_into(&mut st).map_err(|source| AppError::SaveSafetensors { path: out.to_path_buf(), source })?;
    let bpk = out.with_extension("bpk");
    let mut bp = BurnpackStore::from_file(&bpk).auto_extension(false).overwrite(true).metadata(CONFIG_KEY, json);
    model.save_into(&mut bp).map_err(|source| AppError::SaveBurnpack { path: bpk.clone(), source })?;
    Ok(vec![out.to_path_buf(), bpk])
}
