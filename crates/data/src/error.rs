//! The one error type of the data layer. Every variant names the file it is
//! about (and the line, for text formats) so a bad dataset can be fixed
//! without a debugger.

use std::path::{Path, PathBuf};

/// Errors of readers, loaders, transforms and the synthetic writer.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file the layout requires is not there.
    #[error("missing file {}", path.display())]
    MissingFile {
        /// The expected path.
        path: PathBuf,
    },
    /// Any other I/O failure on a file.
    #[error("{}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A text file (cam file, pair.txt, pose file, list) that does not parse.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A binary file (PFM, .npy, PNG, EXR) that is malformed or truncated.
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// Scenes that a split lists but the dataset root does not hold.
    #[error("split `{split}` of {}: {} scene(s) missing: {}", root.display(), missing.len(), missing.join(", "))]
    MissingScenes {
        /// The dataset root.
        root: PathBuf,
        /// The split's name.
        split: String,
        /// The missing scene names.
        missing: Vec<String>,
    },
    /// A depth map whose size is not its image's.
    #[error("depth map {} is {}×{} but image {} is {}×{}", depth.display(), depth_size.0, depth_size.1, image.display(), image_size.0, image_size.1)]
    SizeMismatch {
        /// The depth (or disparity) file.
        depth: PathBuf,
        /// Its width × height.
        depth_size: (usize, usize),
        /// The image file.
        image: PathBuf,
        /// Its width × height.
        image_size: (usize, usize),
    },
    /// A record of a binary file without lines (COLMAP's `*.bin`) that is
    /// malformed or truncated; `offset` is where the record starts.
    #[error("{} at byte {offset}: {message}", path.display())]
    Binary {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record (or field) at fault.
        offset: u64,
        /// What was wrong.
        message: String,
    },
    /// An image whose header claims more pixels than [`crate::formats::raster::MAX_IMAGE_PIXELS`].
    #[error("{}: the header claims {width}×{height} pixels, above the limit of {limit} pixels", path.display())]
    ImageTooLarge {
        /// The image file.
        path: PathBuf,
        /// Claimed width.
        width: u64,
        /// Claimed height.
        height: u64,
        /// The limit on width × height.
        limit: u64,
    },
    /// A split left with no sample; `dropped` says what was left out and why.
    #[error("split `{split}` of {dataset} at {}: no sample left ({dropped})", root.display())]
    EmptySplit {
        /// The dataset's name.
        dataset: String,
        /// The dataset root.
        root: PathBuf,
        /// The split's name.
        split: String,
        /// What the loader left out, by reason.
        dropped: crate::datasets::DropReport,
    },
    /// An option or argument that cannot work (e.g. a crop larger than the image).
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of the data layer.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    /// An I/O error on `path`, turning "not found" into [`DataError::MissingFile`].
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile { path: path.to_path_buf() }
        } else {
            DataError::Io { path: path.to_path_buf(), source }
        }
    }

    /// A malformed binary file.
    pub fn format(path: &Path, message: impl Into<String>) -> Self {
        DataError::Format { path: path.to_path_buf(), message: message.into() }
    }

    /// A malformed record of a binary file, at byte `offset`.
    pub fn binary(path: &Path, offset: usize, message: impl Into<String>) -> Self {
        DataError::Binary { path: path.to_path_buf(), offset: offset as u64, message: message.into() }
    }

    /// A malformed line of a text file.
    pub fn parse(path: &Path, line: usize, message: impl Into<String>) -> Self {
        DataError::Parse { path: path.to_path_buf(), line, message: message.into() }
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| DataError::io(path, e))
}

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    let bytes = read_bytes(path)?;
    String::from_utf8(bytes).map_err(|_| DataError::format(path, "not UTF-8 text"))
}

/// Writes a file whole or not at all, creating its parent folders: see
/// [`write_atomically`].
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically(path, |tmp| std::fs::write(tmp, bytes).map_err(|e| DataError::io(tmp, e)))
}

/// The hidden file beside `path` that [`write_atomically`] writes first.
pub fn temporary_path(path: &Path) -> PathBuf {
    let name = path.file_name().map_or_else(|| "out".into(), |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.tmp"))
}

/// Has `write` fill a temporary file beside `path`, then renames it into
/// place: a process stopped at any moment (a signal, a full disk) leaves
/// either the whole new file or none under its name, never half of one.
/// A failed write removes its temporary file, so a full disk gets its
/// space back.
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let tmp = temporary_path(path);
    let done = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e)));
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    done
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/depth.pfm");
        write_bytes(&path, b"old").unwrap();
        let err = write_atomically(&path, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err(DataError::format(tmp, "disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("disk full"), "{err}");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert!(!temporary_path(&path).exists(), "the temporary file is removed");
        write_bytes(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["depth.pfm"], "nothing but the file itself");
    }
}
