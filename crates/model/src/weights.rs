//! Weights in the interchange naming of docs/model.md (PyTorch state-dict keys) as
//! safetensors. Our module tree uses those names natively (BatchNorm keeps
//! `weight`/`bias`), so no renaming adapter is involved.

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::{ApplyError, ApplyResult, ModuleSnapshot, SafetensorsStore, SafetensorsStoreError};

use crate::model::RamDepth;

/// Errors of reading and writing weights, each naming the file (and the
/// key at fault); an error of burn's stores is kept as the source.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{file}: cannot read weights: no such file")]
    NoFile { file: String },
    /// The file (or bytes) could not be read as safetensors.
    #[error("{file}: cannot read weights")]
    Read {
        file: String,
        #[source]
        source: SafetensorsStoreError,
    },
    #[error("{file}: cannot write weights")]
    Write {
        file: String,
        #[source]
        source: SafetensorsStoreError,
    },
    #[error("{file}: missing key `{key}` (the model expects shape {expected:?})")]
    Missing { file: String, key: String, expected: Vec<usize> },
    #[error("{file}: key `{key}` has shape {found:?}, the model expects {expected:?}")]
    Shape { file: String, key: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor that does not fit the model otherwise than by its shape
    /// (its data type, its data unreadable).
    #[error("{file}: key `{key}` does not fit the model")]
    Apply {
        file: String,
        key: String,
        #[source]
        source: ApplyError,
    },
}

/// Shapes of every tensor the model stores, by interchange name.
pub fn state_shapes(model: &RamDepth) -> BTreeMap<String, Vec<usize>> {
    model.collect(None, None, false).into_iter().map(|t| (t.name.clone(), t.shape.to_vec())).collect()
}

/// Loads a safetensors state dict into `model`. `prefix` selects keys that
/// start with it (e.g. `weights.` in the parity fixture) and strips it.
/// Every model key must be present with its shape; extra keys are ignored.
pub fn load_safetensors(model: &mut RamDepth, path: &Path, prefix: &str) -> Result<(), WeightsError> {
    let file = path.display().to_string();
    if !path.is_file() {
        return Err(WeightsError::NoFile { file });
    }
    let mut store = SafetensorsStore::from_file(path).allow_partial(true).validate(false);
    if !prefix.is_empty() {
        store = store.with_key_remapping(format!("^{}", regex_escape(prefix)), "");
    }
    apply(model, &mut store, file)
}

/// As [`load_safetensors`], from bytes in memory.
pub fn load_safetensors_bytes(model: &mut RamDepth, bytes: Vec<u8>, name: &str) -> Result<(), WeightsError> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true).validate(false);
    apply(model, &mut store, name.to_string())
}

fn apply(model: &mut RamDepth, store: &mut SafetensorsStore, file: String) -> Result<(), WeightsError> {
    let result = model.load_from(store).map_err(|source| WeightsError::Read { file: file.clone(), source })?;
    check_applied(model, result, file)?;
    // A file's weights keep their stored type; the model's are f32.
    *model = crate::precision::master_weights(model.clone());
    Ok(())
}

/// What a store applied to `model`, as an error naming the first key that
/// did not fit (shape, then anything else) or is missing; any format's
/// weights (safetensors, burnpack, PyTorch) are checked by it.
pub fn check_applied(model: &RamDepth, result: ApplyResult, file: String) -> Result<(), WeightsError> {
    if let Some(err) = result.errors.into_iter().next() {
        let key = match &err {
            ApplyError::ShapeMismatch { path, .. }
            | ApplyError::DTypeMismatch { path, .. }
            | ApplyError::AdapterError { path, .. }
            | ApplyError::LoadError { path, .. } => path.clone(),
        };
        return Err(match err {
            ApplyError::ShapeMismatch { expected, found, .. } => WeightsError::Shape { file, key, expected: expected.to_vec(), found: found.to_vec() },
            other => WeightsError::Apply { file, key, source: other },
        });
    }
    if let Some((key, _)) = result.missing.first() {
        let expected = state_shapes(model).get(key).cloned().unwrap_or_default();
        return Err(WeightsError::Missing { file, expected, key: key.clone() });
    }
    Ok(())
}

/// Writes the model's state dict (parameters and BatchNorm statistics) in the
/// interchange naming, loadable by PyTorch `load_state_dict`.
pub fn save_safetensors(model: &RamDepth, path: &Path) -> Result<(), WeightsError> {
    let file = path.display().to_string();
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    model.save_into(&mut store).map_err(|source| WeightsError::Write { file, source })
}

/// The model's state dict as safetensors bytes.
pub fn to_safetensors_bytes(model: &RamDepth) -> Result<Vec<u8>, WeightsError> {
    let mut store = SafetensorsStore::from_bytes(None);
    let err = |source| WeightsError::Write { file: "<memory>".into(), source };
    model.save_into(&mut store).map_err(err)?;
    store.get_bytes().map_err(err)
}

fn regex_escape(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c.to_string() } else { format!("\\{c}") }).collect()
}
