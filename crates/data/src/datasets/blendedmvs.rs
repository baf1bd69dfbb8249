//! BlendedMVS (low-res set, 768×576):
//! `<scan>/blended_images/{id:08d}.jpg`, `<scan>/cams/{id:08d}_cam.txt`,
//! `<scan>/cams/pair.txt`, `<scan>/rendered_depth_maps/{id:08d}.pfm`, and the
//! lists `BlendedMVS_training.txt`, `validation_list.txt` (CRLF) at the root.
//!
//! Protocol: one sample per pair.txt reference with at least N sources,
//! sources = its top-N entries in score order; valid = gt > 0 (RAMDepth's
//! depth-range mask never fires).

use std::path::{Path, PathBuf};

use super::{
    check_depth_size, check_not_empty, check_num_sources, check_scenes, image_size, impl_burn_dataset, list_dirs, read_list, same_size, DropReason, DropReport,
    MultiViewDataset, Split,
};
use crate::error::{DataError, Result};
use crate::formats::cam::{read_cam, TwoValueDepth};
use crate::formats::pair::read_pair;
use crate::formats::pfm::read_pfm;
use crate::formats::raster::read_image_checked;
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};

/// The training list at the root.
pub const TRAINING_LIST: &str = "BlendedMVS_training.txt";
/// The validation list at the root (CRLF line endings).
pub const VALIDATION_LIST: &str = "validation_list.txt";
/// RAMDepth's test scans (= the validation list).
pub const TEST_SCANS: [&str; 7] = [
    "5b7a3890fc8fcf6781e2593a",
    "5c189f2326173c3a09ed7ef3",
    "5b950c71608de421b1e7318f",
    "5a6400933d809f1d8200af15",
    "59d2657f82ca7774b1ec081d",
    "5ba19a8a360c7c30c1c169df",
    "59817e4a1bd4b175e7038d19",
];

/// Whether a folder name is a BlendedMVS scan id (24 hex characters).
pub fn is_scan_id(name: &str) -> bool {
    name.len() == 24 && name.chars().all(|c| c.is_ascii_hexdigit())
}

/// Options of the BlendedMVS loader.
#[derive(Clone, Debug, PartialEq)]
pub struct BlendedMvsOptions {
    /// Dataset root (holding the scan folders and lists).
    pub root: PathBuf,
    /// Train = `BlendedMVS_training.txt`, Val = `validation_list.txt`, Test =
    /// RAMDepth's 7 scans, All = every scan folder.
    pub split: Split,
    /// Sources per sample (4 in RAMDepth).
    pub num_sources: usize,
    /// Use `{id}_masked.jpg` instead of the unmasked image RAMDepth uses.
    pub masked_images: bool,
    /// Meaning of a 2-value depth line (BlendedMVS files have 4 values).
    pub two_value_depth: TwoValueDepth,
}

impl BlendedMvsOptions {
    /// RAMDepth's settings for a split.
    pub fn new(root: impl Into<PathBuf>, split: Split) -> Self {
        Self { root: root.into(), split, num_sources: 4, masked_images: false, two_value_depth: TwoValueDepth::MinMax }
    }
}

#[derive(Clone, Debug)]
struct Entry {
    scan: String,
    reference: usize,
    sources: Vec<usize>,
}

/// The BlendedMVS loader.
#[derive(Clone, Debug)]
pub struct BlendedMvs {
    options: BlendedMvsOptions,
    entries: Vec<Entry>,
    dropped: DropReport,
}

impl BlendedMvs {
    /// Reads the split's lists and every scan's pair.txt. References with
    /// fewer sources than `num_sources` are left out and counted in
    /// [`Self::dropped`]; a split left with no sample is
    /// [`DataError::EmptySplit`].
    pub fn open(options: BlendedMvsOptions) -> Result<Self> {
        check_num_sources(options.num_sources)?;
        let root = &options.root;
        let scans: Vec<String> = match &options.split {
            Split::Train => read_list(&root.join(TRAINING_LIST))?,
            Split::Val => read_list(&root.join(VALIDATION_LIST))?,
            Split::Test => TEST_SCANS.iter().map(|s| s.to_string()).collect(),
            Split::All => list_dirs(root, is_scan_id)?,
            Split::Scenes(s) => s.clone(),
        };
        check_scenes(root, &options.split, &scans, |s| root.join(s).is_dir())?;
        let mut entries = Vec::new();
        let mut dropped = DropReport::default();
        for scan in scans {
            for pair in read_pair(&root.join(&scan).join("cams").join("pair.txt"))? {
                if pair.sources.len() >= options.num_sources {
                    let sources = pair.sources[..options.num_sources].iter().map(|s| s.0).collect();
                    entries.push(Entry { scan: scan.clone(), reference: pair.reference, sources });
                } else {
                    dropped.add(DropReason::FewPairSources { wanted: options.num_sources }, 1);
                }
            }
        }
        check_not_empty(entries.len(), "BlendedMVS", root, &options.split, &dropped)?;
        Ok(Self { options, entries, dropped })
    }

    /// What [`Self::open`] left out of the split, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    /// The options it was opened with.
    pub fn options(&self) -> &BlendedMvsOptions {
        &self.options
    }

    fn image_path(&self, scan: &str, id: usize) -> PathBuf {
        let suffix = if self.options.masked_images { "_masked" } else { "" };
        self.options.root.join(scan).join("blended_images").join(format!("{id:08}{suffix}.jpg"))
    }

    fn cam_path(&self, scan: &str, id: usize) -> PathBuf {
        self.options.root.join(scan).join("cams").join(format!("{id:08}_cam.txt"))
    }

    fn depth_path(&self, scan: &str, id: usize) -> PathBuf {
        self.options.root.join(scan).join("rendered_depth_maps").join(format!("{id:08}.pfm"))
    }

    fn depth(&self, scan: &str, id: usize, image: &Path, image_wh: (usize, usize)) -> Result<DepthMap> {
        let path = self.depth_path(scan, id);
        let pfm = read_pfm(&path)?;
        if pfm.channels != 1 {
            return Err(DataError::format(&path, "depth PFM must have one channel (Pf)"));
        }
        check_depth_size(&path, (pfm.width, pfm.height), image, image_wh)?;
        Ok(DepthMap::from_raw(pfm.width, pfm.height, pfm.data))
    }

    fn views(&self, index: usize) -> (&Entry, Vec<usize>) {
        let e = &self.entries[index];
        (e, std::iter::once(e.reference).chain(e.sources.iter().copied()).collect())
    }
}

impl MultiViewDataset for BlendedMvs {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let e = &self.entries[index];
        SampleId {
            dataset: DatasetKind::BlendedMvs,
            scene: e.scan.clone(),
            reference: ViewId::new(e.reference),
            sources: e.sources.iter().map(|&s| ViewId::new(s)).collect(),
            light: None,
        }
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let (e, views) = self.views(index);
        // Sizes from the headers first: the depth map is checked against the
        // reference's, every source's against it, and only then is any
        // image decoded.
        let ref_path = self.image_path(&e.scan, e.reference);
        let wh = image_size(&ref_path)?;
        let depth = self.depth(&e.scan, e.reference, &ref_path, wh)?;
        let mut images: Vec<Image> = Vec::with_capacity(views.len());
        let (mut intrinsics, mut extrinsics) = (Vec::new(), Vec::new());
        for &v in &views {
            let path = self.image_path(&e.scan, v);
            let img = read_image_checked(&path, |w, h| same_size(&path, (w, h), wh))?;
            images.push(img);
            let cam = read_cam(&self.cam_path(&e.scan, v), self.options.two_value_depth)?;
            intrinsics.push(cam.intrinsic);
            extrinsics.push(cam.extrinsic);
        }
        let reference = images.remove(0);
        Ok(MultiViewSample { reference, sources: images, intrinsics, extrinsics, depth, scale: 1.0, id: self.sample_id(index) })
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let (e, views) = self.views(index);
        let image = self.image_path(&e.scan, views[view]);
        let wh = image_size(&image)?;
        self.depth(&e.scan, views[view], &image, wh)
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

impl_burn_dataset!(BlendedMvs);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_ids_are_24_hex() {
        assert!(TEST_SCANS.iter().all(|s| is_scan_id(s)));
        assert!(!is_scan_id("5b7a3890fc8fcf6781e2593"));
        assert!(!is_scan_id("5b7a3890fc8fcf6781e2593z"));
    }
}
