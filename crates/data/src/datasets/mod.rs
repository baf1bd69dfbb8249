//! One loader per dataset, each reading the real on-disk layout (see
//! `docs/datasets.md`), plus what they share: splits, the loader trait and
//! a few checks.

pub mod blendedmvs;
pub mod dtu;
pub mod posed;
pub mod tartanair;
pub mod unreal;

use std::path::{Path, PathBuf};

use crate::error::{read_text, DataError, Result};
use crate::sample::{DepthMap, MultiViewSample, SampleId};

pub use blendedmvs::{BlendedMvs, BlendedMvsOptions};
pub use dtu::{Dtu, DtuDepthSource, DtuLayout, DtuLight, DtuOptions, QuarterDepth};
pub use posed::{keyframe_sources, pose_distance, PosedDataset, SourceRule, DVMVS_KEYFRAME_DISTANCE};
pub use tartanair::{TartanAir, TartanAirOptions};
pub use unreal::{UnrealDisparity, UnrealIntrinsics, UnrealOptions, UnrealProtocol, UnrealStereo4k};

/// Which scenes of a dataset to use.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Split {
    /// The dataset's training split.
    Train,
    /// The validation split.
    Val,
    /// The test split of RAMDepth's evaluation.
    Test,
    /// Every scene found under the root.
    All,
    /// These scenes, by name.
    Scenes(Vec<String>),
}

impl Split {
    /// Lower-case name for messages and list files.
    pub fn name(&self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::All => "all",
            Split::Scenes(_) => "scenes",
        }
    }
}

/// Why a loader left a candidate sample out of its split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DropReason {
    /// A pair.txt reference listing fewer sources than the `wanted` ones.
    FewPairSources {
        /// The loader's `num_sources`.
        wanted: usize,
    },
    /// A frame with fewer than `wanted` earlier frames to take its sources
    /// from (TartanAir, UnrealStereo4K video).
    FewPreviousFrames {
        /// The loader's `num_sources`.
        wanted: usize,
    },
    /// A listed UnrealStereo4K frame that is its scene's last, so has no
    /// successor to target.
    NoSuccessor,
    /// A view of a posed scene (transforms.json, posed video) without a
    /// depth file.
    NoDepthFile,
    /// A view of a posed scene with fewer than `wanted` views overlapping it.
    FewOverlappingViews {
        /// The loader's `num_sources`.
        wanted: usize,
    },
    /// A posed video frame whose pose is not finite (lost tracking).
    NonFinitePose,
    /// A posed video frame with fewer than `wanted` previous frames that
    /// pass the keyframe rule ([`posed::keyframe_sources`]).
    FewKeyframes {
        /// The loader's `num_sources`.
        wanted: usize,
    },
}

impl std::fmt::Display for DropReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DropReason::FewPairSources { wanted } => write!(f, "reference(s) with fewer than {wanted} sources in pair.txt"),
            DropReason::FewPreviousFrames { wanted } => write!(f, "frame(s) with fewer than {wanted} previous frames"),
            DropReason::NoSuccessor => write!(f, "listed frame(s) without a successor frame"),
            DropReason::NoDepthFile => write!(f, "view(s) without a depth file"),
            DropReason::FewOverlappingViews { wanted } => write!(f, "view(s) with fewer than {wanted} overlapping views"),
            DropReason::NonFinitePose => write!(f, "frame(s) with a non-finite pose"),
            DropReason::FewKeyframes { wanted } => write!(f, "frame(s) with fewer than {wanted} previous keyframes"),
        }
    }
}

/// What a loader left out of its split, counted by reason: returned by each
/// loader's `dropped()` and [`MultiViewDataset::drop_report`], and carried
/// by [`DataError::EmptySplit`]. Its `Display` is one line, e.g. `3
/// reference(s) with fewer than 4 sources in pair.txt, 2 listed frame(s)
/// without a successor frame`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DropReport {
    /// (reason, count), each reason once, in the order first met.
    pub dropped: Vec<(DropReason, usize)>,
}

impl DropReport {
    /// Counts `count` more samples left out for `reason`.
    pub fn add(&mut self, reason: DropReason, count: usize) {
        if count == 0 {
            return;
        }
        match self.dropped.iter_mut().find(|(r, _)| *r == reason) {
            Some((_, n)) => *n += count,
            None => self.dropped.push((reason, count)),
        }
    }

    /// How many were left out for `reason`.
    pub fn count(&self, reason: DropReason) -> usize {
        self.dropped.iter().find(|(r, _)| *r == reason).map_or(0, |(_, n)| *n)
    }

    /// How many were left out in all.
    pub fn total(&self) -> usize {
        self.dropped.iter().map(|(_, n)| n).sum()
    }

    /// Whether nothing was left out.
    pub fn is_empty(&self) -> bool {
        self.dropped.is_empty()
    }
}

impl std::fmt::Display for DropReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.dropped.is_empty() {
            return write!(f, "nothing dropped");
        }
        for (i, (reason, n)) in self.dropped.iter().enumerate() {
            write!(f, "{}{n} {reason}", if i > 0 { ", " } else { "" })?;
        }
        Ok(())
    }
}

/// `Err(DataError::EmptySplit)` when a loader is left with no entry.
pub(crate) fn check_not_empty(len: usize, dataset: &str, root: &Path, split: &Split, dropped: &DropReport) -> Result<()> {
    if len > 0 {
        return Ok(());
    }
    Err(DataError::EmptySplit { dataset: dataset.to_string(), root: root.to_path_buf(), split: split.name().to_string(), dropped: dropped.clone() })
}

/// A multi-view dataset: indexable samples, each also able to give the
/// ground-truth depth of any of its views (used to check geometry, and for
/// losses that need source depth).
pub trait MultiViewDataset: Send + Sync {
    /// Number of samples.
    fn len(&self) -> usize;

    /// Whether there is no sample.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The id of sample `index` (no I/O). Panics if `index >= len()`.
    fn sample_id(&self, index: usize) -> SampleId;

    /// Loads sample `index`. Panics if `index >= len()`.
    fn sample(&self, index: usize) -> Result<MultiViewSample>;

    /// Ground-truth depth of view `view` of sample `index` (0 = reference,
    /// k = k-th source) at the sample's resolution, under the same validity
    /// rules as the reference depth.
    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap>;

    /// What the loader left out of its split when it was opened, and why
    /// (empty for datasets that drop nothing).
    fn drop_report(&self) -> DropReport {
        DropReport::default()
    }
}

impl<T: MultiViewDataset + ?Sized> MultiViewDataset for std::sync::Arc<T> {
    fn len(&self) -> usize {
        (**self).len()
    }
    fn sample_id(&self, index: usize) -> SampleId {
        (**self).sample_id(index)
    }
    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        (**self).sample(index)
    }
    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        (**self).view_depth(index, view)
    }
    fn drop_report(&self) -> DropReport {
        (**self).drop_report()
    }
}

/// Implements burn's `Dataset` (with its boxed `DatasetError`) for a loader,
/// so it plugs into `DataLoaderBuilder`; `MultiViewDataset::sample` keeps
/// the typed [`DataError`].
macro_rules! impl_burn_dataset {
    ($t:ty) => {
        impl burn::data::dataset::Dataset<$crate::sample::MultiViewSample> for $t {
            fn get(&self, index: usize) -> std::result::Result<$crate::sample::MultiViewSample, burn::data::dataset::DatasetError> {
                $crate::datasets::MultiViewDataset::sample(self, index).map_err(burn::data::dataset::DatasetError::new)
            }
            fn len(&self) -> usize {
                $crate::datasets::MultiViewDataset::len(self)
            }
        }
    };
}
pub(crate) use impl_burn_dataset;

/// Reads a scene list: one name a line, CRLF or LF, blank lines and
/// surrounding spaces ignored.
pub fn read_list(path: &Path) -> Result<Vec<String>> {
    Ok(read_text(path)?.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect())
}

/// Fails with [`DataError::MissingScenes`] naming every wanted scene for
/// which `exists` is false.
pub fn check_scenes(root: &Path, split: &Split, wanted: &[String], exists: impl Fn(&str) -> bool) -> Result<()> {
    let missing: Vec<String> = wanted.iter().filter(|s| !exists(s)).cloned().collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(DataError::MissingScenes { root: root.to_path_buf(), split: split.name().to_string(), missing })
    }
}

/// Sorted names of the sub-folders of `dir` that satisfy `keep`.
pub fn list_dirs(dir: &Path, keep: impl Fn(&str) -> bool) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if entry.path().is_dir() && keep(&name) {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

/// Errors unless a depth map is the size of its image.
pub fn check_depth_size(depth: &Path, depth_size: (usize, usize), image: &Path, image_size: (usize, usize)) -> Result<()> {
    if depth_size == image_size {
        Ok(())
    } else {
        Err(DataError::SizeMismatch { depth: depth.to_path_buf(), depth_size, image: image.to_path_buf(), image_size })
    }
}

/// Width and height of an image file from its header (no decoding), checked
/// against the limits of [`crate::formats::raster::image_dimensions`].
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    crate::formats::raster::image_dimensions(path)
}

/// Errors unless an image's header size is the reference's (`image is W×H,
/// reference w×h`).
pub(crate) fn same_size(path: &Path, size: (usize, usize), reference: (usize, usize)) -> Result<()> {
    if size == reference {
        Ok(())
    } else {
        Err(DataError::format(path, format!("image is {}×{}, reference {}×{}", size.0, size.1, reference.0, reference.1)))
    }
}

/// Errors unless `num_sources` is at least 1.
pub(crate) fn check_num_sources(n: usize) -> Result<()> {
    if n == 0 {
        Err(DataError::Invalid("num_sources must be at least 1".into()))
    } else {
        Ok(())
    }
}

/// `root.join(a).join(b)…` for path components.
pub(crate) fn join(root: &Path, parts: &[&str]) -> PathBuf {
    parts.iter().fold(root.to_path_buf(), |p, s| p.join(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_accept_crlf_and_blank_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("validation_list.txt");
        std::fs::write(&p, "a\r\nb \r\n\r\nc").unwrap();
        assert_eq!(read_list(&p).unwrap(), vec!["a", "b", "c"]);
        assert!(matches!(read_list(&dir.path().join("none.txt")), Err(DataError::MissingFile { .. })));
    }

    #[test]
    fn missing_scenes_are_all_named() {
        let wanted = vec!["x".to_string(), "y".to_string(), "z".to_string()];
        let err = check_scenes(Path::new("/r"), &Split::Test, &wanted, |s| s == "y").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("`test`") && msg.contains("x, z") && msg.contains("2 scene(s)"), "{msg}");
    }

    #[test]
    fn depth_size_mismatch_names_both_files() {
        let err = check_depth_size(Path::new("d.pfm"), (4, 3), Path::new("i.png"), (8, 6)).unwrap_err().to_string();
        assert_eq!(err, "depth map d.pfm is 4×3 but image i.png is 8×6");
    }
}
