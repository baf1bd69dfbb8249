//! Checkpoints: model (burnpack, keeps parameter ids for the optimizer),
//! optimizer state, step and resolved config, written atomically as a
//! directory that is renamed into place only when complete, with a
//! manifest of each file's size and CRC-32 written last, so that a resume
//! can tell an intact checkpoint from a damaged one before loading it.

use std::fs;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::Device;
use ramdepth_model::{RamDepth, RamDepthConfig};
use serde::{Deserialize, Serialize};

use crate::error::{ConfigDifference, TrainError};

/// Everything besides tensors that a resumed run needs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    /// Steps completed.
    pub step: usize,
    pub seed: u64,
    /// Best validation MAE so far and its step.
    pub best_mae: Option<(f64, usize)>,
    /// Steps skipped for a non-finite loss or gradient.
    pub skipped_steps: usize,
}

const MODEL: &str = "model.bpk";
/// The moving average of the weights, in step checkpoints of a run with
/// `train.ema_decay` (the `best` checkpoint's model is the average itself).
const AVERAGE: &str = "ema.bpk";
const OPTIMIZER: &str = "optimizer.bpk";
const STATE: &str = "state.json";
const MODEL_CONFIG: &str = "model_config.json";
const RUN_CONFIG: &str = "config.toml";
/// Size and CRC-32 of every other file, written last.
const MANIFEST: &str = "manifest.json";
/// Where damaged checkpoints are moved, beside the intact ones.
pub const QUARANTINE: &str = "corrupt";

/// One file of a checkpoint as its manifest records it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
struct FileEntry {
    name: String,
    bytes: u64,
    crc32: u32,
}

fn file_entry(path: &Path) -> Result<FileEntry, TrainError> {
    let data = fs::read(path).map_err(TrainError::io("reading", path))?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
    Ok(FileEntry { name, bytes: data.len() as u64, crc32: crc32fast::hash(&data) })
}

/// Folds BatchNorm's pending running statistics into the values a save
/// reads. burn keeps each training forward's new statistics per thread and
/// folds them in at the next read, while a save (a module visit) reads only
/// the folded value: without this, a checkpoint would hold the statistics
/// of the step before unless a validation happened to fold them first.
pub fn settle_running_statistics(model: &RamDepth) {
    // `valid()` folds every RunningState (they are shared with the copy).
    let _ = model.valid();
}

/// Writes `dir/<name>` atomically: into `dir/.<name>.tmp`, then rename.
/// An existing checkpoint of that name is replaced.
#[allow(clippy::too_many_arguments)]
pub fn save_checkpoint(
    dir: &Path,
    name: &str,
    model: &RamDepth,
    average: Option<&RamDepth>,
    model_config: &RamDepthConfig,
    optimizer: &ModuleOptimizer,
    state: &TrainState,
    run_config_toml: &str,
) -> Result<PathBuf, TrainError> {
    fs::create_dir_all(dir).map_err(TrainError::io("creating", dir))?;
    let tmp = dir.join(format!(".{name}.tmp"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(TrainError::io("removing", &tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(TrainError::io("creating", &tmp))?;
    // A failed save (a full disk, say) leaves neither a partial checkpoint
    // nor the space its partial files took.
    let written = (|| -> Result<(), TrainError> {
        settle_running_statistics(model);
        for (file, m) in [(MODEL, Some(model)), (AVERAGE, average)] {
            let Some(m) = m else { continue };
            let path = tmp.join(file);
            let mut store = BurnpackStore::from_file(&path).overwrite(true);
            m.save_into(&mut store).map_err(|source| TrainError::ModelRecord { action: "saving", path, source })?;
        }
        let path = tmp.join(OPTIMIZER);
        optimizer.save(&path).map_err(|source| TrainError::OptimizerRecord { action: "saving", path, source })?;
        let write = |file: &str, text: String| {
            let path = tmp.join(file);
            fs::write(&path, text).map_err(TrainError::io("writing", &path))
        };
        write(STATE, serde_json::to_string_pretty(state).expect("state serialises"))?;
        write(MODEL_CONFIG, serde_json::to_string_pretty(model_config).expect("config serialises"))?;
        write(RUN_CONFIG, run_config_toml.to_string())?;
        let mut entries = Vec::new();
        for file in [MODEL, AVERAGE, OPTIMIZER, STATE, MODEL_CONFIG, RUN_CONFIG] {
            let path = tmp.join(file);
            if path.is_file() {
                entries.push(file_entry(&path)?);
            }
        }
        write(MANIFEST, serde_json::to_string_pretty(&entries).expect("manifest serialises"))
    })();
    if let Err(e) = written {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let target = dir.join(name);
    if target.exists() {
        // Renaming over a non-empty directory is not atomic: move it aside first.
        let old = dir.join(format!(".{name}.old"));
        let _ = fs::remove_dir_all(&old);
        fs::rename(&target, &old).map_err(TrainError::io("moving aside", &target))?;
        fs::rename(&tmp, &target).map_err(TrainError::io("renaming into place", &target))?;
        let _ = fs::remove_dir_all(&old);
    } else {
        fs::rename(&tmp, &target).map_err(TrainError::io("renaming into place", &target))?;
    }
    Ok(target)
}

/// Checkpoint directory name for a step, sortable.
pub fn step_name(step: usize) -> String {
    format!("step-{step:09}")
}

/// Completed step checkpoints in `dir`, oldest first.
pub fn step_checkpoints(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step-")))
        .filter(|p| p.join(STATE).is_file())
        .collect();
    found.sort();
    found
}

/// Why a checkpoint cannot be trusted, or `None` when every file its
/// manifest lists is there with its recorded size and CRC-32. A checkpoint
/// without a manifest is checked for its files only.
pub fn damage(ckpt: &Path) -> Option<String> {
    let manifest = ckpt.join(MANIFEST);
    let Ok(text) = fs::read_to_string(&manifest) else {
        return [MODEL, OPTIMIZER, STATE, MODEL_CONFIG].iter().find(|f| !ckpt.join(f).is_file()).map(|f| format!("{f} is missing (and so is {MANIFEST})"));
    };
    let entries: Vec<FileEntry> = match serde_json::from_str(&text) {
        Ok(e) => e,
        Err(e) => return Some(format!("{MANIFEST} does not parse: {e}")),
    };
    for want in &entries {
        match file_entry(&ckpt.join(&want.name)) {
            Err(_) => return Some(format!("{} is missing", want.name)),
            Ok(got) if got.bytes != want.bytes => return Some(format!("{} holds {} bytes, the manifest says {}", want.name, got.bytes, want.bytes)),
            Ok(got) if got.crc32 != want.crc32 => return Some(format!("{} does not match its CRC-32", want.name)),
            Ok(_) => {}
        }
    }
    None
}

/// [`damage`] as an error, so that a checkpoint known to be damaged is
/// never parsed.
pub fn refuse_damaged(ckpt: &Path) -> Result<(), TrainError> {
    match damage(ckpt) {
        Some(why) if ckpt.join(MANIFEST).is_file() => Err(TrainError::DamagedCheckpoint { path: ckpt.to_path_buf(), why }),
        _ => Ok(()),
    }
}

/// Moves a damaged checkpoint into `QUARANTINE/` beside it (never deletes
/// it) and returns where it went.
pub fn quarantine(ckpt: &Path) -> Result<PathBuf, TrainError> {
    let parent = ckpt.parent().unwrap_or(Path::new("."));
    let aside = parent.join(QUARANTINE);
    fs::create_dir_all(&aside).map_err(TrainError::io("creating", &aside))?;
    let name = ckpt.file_name().and_then(|n| n.to_str()).unwrap_or("checkpoint").to_string();
    let mut target = aside.join(&name);
    let mut n = 1;
    while target.exists() {
        target = aside.join(format!("{name}.{n}"));
        n += 1;
    }
    fs::rename(ckpt, &target).map_err(TrainError::io("moving aside", ckpt))?;
    Ok(target)
}

/// Completes a replacement of `dir/<name>` that a crash interrupted
/// between its two renames (the old copy moved aside, the new one not yet
/// in place): the new copy if it is intact, else the old one. Returns what
/// it did, if anything.
pub fn recover_interrupted(dir: &Path, name: &str) -> Result<Option<String>, TrainError> {
    let target = dir.join(name);
    if target.exists() {
        return Ok(None);
    }
    let (tmp, old) = (dir.join(format!(".{name}.tmp")), dir.join(format!(".{name}.old")));
    for (candidate, what) in [(&tmp, "the completed new copy"), (&old, "the previous copy")] {
        if candidate.join(MANIFEST).is_file() && damage(candidate).is_none() {
            fs::rename(candidate, &target).map_err(TrainError::io("renaming into place", &target))?;
            return Ok(Some(format!("{} was missing after an interrupted save: restored {what}", target.display())));
        }
    }
    if old.join(STATE).is_file() {
        fs::rename(&old, &target).map_err(TrainError::io("renaming into place", &target))?;
        return Ok(Some(format!("{} was missing after an interrupted save: restored the previous copy", target.display())));
    }
    Ok(None)
}

/// Settles what interrupted saves left in `dir` (a kill between the files
/// and the rename, or a save that failed and could not clean up): a
/// complete copy whose checkpoint is missing is put in place as
/// [`recover_interrupted`] does, and every other `.step-*.tmp` or
/// `.step-*.old` folder is removed. Returns what it did, one line each.
pub fn sweep_interrupted(dir: &Path) -> Result<Vec<String>, TrainError> {
    let mut done = Vec::new();
    let leftovers: Vec<PathBuf> = fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(".step-") && (n.ends_with(".tmp") || n.ends_with(".old"))))
        .collect();
    for path in leftovers {
        let file_name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let name = &file_name[1..file_name.len() - 4];
        if let Some(what) = recover_interrupted(dir, name)? {
            done.push(what);
        }
        if path.exists() {
            fs::remove_dir_all(&path).map_err(TrainError::io("removing", &path))?;
            done.push(format!("removed {}, left by an interrupted save", path.display()));
        }
    }
    Ok(done)
}

/// The train state a checkpoint holds.
pub fn load_state(ckpt: &Path) -> Result<TrainState, TrainError> {
    let path = ckpt.join(STATE);
    let text = fs::read_to_string(&path).map_err(TrainError::io("reading", &path))?;
    serde_json::from_str(&text).map_err(|source| TrainError::Json { path, source })
}

/// Removes all but the newest `keep` step checkpoints.
pub fn prune(dir: &Path, keep: usize) -> Result<(), TrainError> {
    let all = step_checkpoints(dir);
    for old in &all[..all.len().saturating_sub(keep.max(1))] {
        fs::remove_dir_all(old).map_err(TrainError::io("removing", old))?;
    }
    Ok(())
}

/// The model config a checkpoint was trained with.
pub fn checkpoint_model_config(ckpt: &Path) -> Result<RamDepthConfig, TrainError> {
    let path = ckpt.join(MODEL_CONFIG);
    let text = fs::read_to_string(&path).map_err(TrainError::io("reading", &path))?;
    serde_json::from_str(&text).map_err(|source| TrainError::Json { path, source })
}

/// The first field where two configs differ (`found` the checkpoint's).
pub fn config_mismatch(found: &RamDepthConfig, expected: &RamDepthConfig) -> Option<ConfigDifference> {
    if found == expected {
        return None;
    }
    let a = serde_json::to_value(expected).expect("config serialises");
    let b = serde_json::to_value(found).expect("config serialises");
    let (key, config, checkpoint) = a
        .as_object()
        .and_then(|a| a.iter().find(|(k, v)| b.get(k.as_str()) != Some(v)).map(|(k, v)| (k.clone(), v.clone(), b[k.as_str()].clone())))
        .unwrap_or_default();
    Some(ConfigDifference { key, checkpoint, config })
}

/// Refuses a checkpoint of another model config, naming the first field
/// that differs.
pub fn check_config(ckpt: &Path, expected: &RamDepthConfig) -> Result<(), TrainError> {
    let found = checkpoint_model_config(ckpt)?;
    match config_mismatch(&found, expected) {
        None => Ok(()),
        Some(difference) => Err(TrainError::ConfigMismatch { path: ckpt.to_path_buf(), difference }),
    }
}

/// Loads the model of a checkpoint directory (config checked first).
pub fn load_checkpoint_model(ckpt: &Path, config: &RamDepthConfig, device: &Device) -> Result<RamDepth, TrainError> {
    if !ckpt.exists() {
        return Err(TrainError::NoCheckpoint { path: ckpt.to_path_buf() });
    }
    refuse_damaged(ckpt)?;
    check_config(ckpt, config)?;
    load_model_file(&ckpt.join(MODEL), config, device)
}

/// The moving average of the weights a step checkpoint holds, if its run
/// kept one.
pub fn load_checkpoint_average(ckpt: &Path, config: &RamDepthConfig, device: &Device) -> Result<Option<RamDepth>, TrainError> {
    let path = ckpt.join(AVERAGE);
    if !path.is_file() {
        return Ok(None);
    }
    check_config(ckpt, config)?;
    load_model_file(&path, config, device).map(Some)
}

/// A record file's bytes, read whole: burn reads a file-backed record's
/// tensors lazily, on a device thread, and a file shorter than its header
/// claims then panics there instead of failing the load.
fn record_bytes(path: &Path) -> Result<burn::tensor::Bytes, TrainError> {
    let data = fs::read(path).map_err(TrainError::io("reading", path))?;
    Ok(burn::tensor::Bytes::from_bytes_vec(data))
}

/// Refuses an optimizer record that burn-optim 0.22.1 would panic on
/// while loading it (`ModuleOptimizer::load_record` expects every tensor
/// to carry its parameter's id): one whose manifest was lost, damaged.
fn check_optimizer_record(bytes: &burn::tensor::Bytes, path: &Path) -> Result<(), TrainError> {
    let damaged = |source| TrainError::DamagedOptimizerRecord { path: path.to_path_buf(), source };
    let reader = burn::store::burn_pack::Reader::from_bytes(bytes.clone()).map_err(damaged)?;
    for tensor in reader.into_tensors().map_err(damaged)? {
        let (name, _, _, param_id, _) = tensor.into_parts().map_err(damaged)?;
        if param_id.is_none() {
            return Err(TrainError::UnnamedOptimizerState { path: path.to_path_buf(), name });
        }
    }
    Ok(())
}

fn load_model_file(path: &Path, config: &RamDepthConfig, device: &Device) -> Result<RamDepth, TrainError> {
    let mut model = config.init(device);
    let mut store = BurnpackStore::from_bytes(Some(record_bytes(path)?));
    model.load_from(&mut store).map_err(|source| TrainError::ModelRecord { action: "loading", path: path.to_path_buf(), source })?;
    // A record's weights keep their stored type; the model's are f32.
    Ok(ramdepth_model::precision::master_weights(model))
}

/// Loads the optimizer state and the train state of a checkpoint.
///
/// burn materialises the optimizer state on its default device (`BURN_DEVICE`,
/// else the first backend compiled in, a GPU one before the CPU) and moves
/// each parameter's state to that parameter's device at the next step, so
/// the training device needs no pinning here.
pub fn load_checkpoint_state(ckpt: &Path, optimizer: ModuleOptimizer) -> Result<(ModuleOptimizer, TrainState), TrainError> {
    refuse_damaged(ckpt)?;
    let path = ckpt.join(OPTIMIZER);
    let bytes = record_bytes(&path)?;
    check_optimizer_record(&bytes, &path)?;
    let optimizer = optimizer.from_bytes(bytes).map_err(|source| TrainError::OptimizerRecord { action: "loading", path, source })?;
    Ok((optimizer, load_state(ckpt)?))
}
