//! DTU in MVSNet's preprocessing.
//!
//! Training layout: `Cameras/train/{v:08d}_cam.txt` (shared by all scans, K
//! for 160×128: rows 0–1 ×4 for the 640×512 images), `Cameras/pair.txt`,
//! `Rectified/scan{N}_train/rect_{v+1:03d}_{l}_r5000.png` (1-based view in the
//! name, light l = 0..6), `Depths/scan{N}_train/depth_map_{v:04d}.pfm`
//! (160×128 in MVSNet's release, 640×512 in others: both accepted), optional
//! `Depths_raw/scan{N}/depth_map_{v:04d}.pfm` (1600×1200: halved, then rows
//! 44.., cols 80.. cropped to the image size). Depth in millimetres, depth
//! line `425.0 2.5` = (min, interval).
//!
//! Test layout: `scan{N}/images/{v:08d}.jpg`, `scan{N}/cams/{v:08d}_cam.txt`
//! (K at the image's resolution), `scan{N}/pair.txt`; no ground-truth depth
//! (samples have an all-invalid depth map).

use std::path::PathBuf;

use super::{
    check_not_empty, check_num_sources, check_scenes, image_size, impl_burn_dataset, list_dirs, same_size, DropReason, DropReport, MultiViewDataset, Split,
};
use crate::error::{DataError, Result};
use crate::formats::cam::{read_cam, Cam, TwoValueDepth};
use crate::formats::pair::{read_pair, PairEntry};
use crate::formats::pfm::read_pfm;
use crate::formats::raster::read_image_checked;
use crate::geometry::scale_intrinsics;
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
use crate::transforms::{resize_depth, resize_image};

/// Training scans.
pub const TRAIN_SCANS: [u32; 79] = [
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53, 55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83,
    84, 85, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113, 115, 116, 119, 120, 121, 122, 123,
    124, 125, 126, 127, 128,
];
/// Validation scans.
pub const VAL_SCANS: [u32; 18] = [3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117];
/// Test scans.
pub const TEST_SCANS: [u32; 22] = [1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118];
/// Number of lights of the rectified training images.
pub const LIGHTS: usize = 7;
/// The training cams are for images 4× smaller than the rectified ones.
pub const TRAINING_CAM_SCALE: f64 = 4.0;
/// Crop of the halved raw depth: (column, row) offset.
pub const RAW_CROP_OFFSET: (usize, usize) = (80, 44);

/// Which of MVSNet's two folder layouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DtuLayout {
    /// `Cameras/`, `Rectified/`, `Depths/` (the training download).
    Training,
    /// `scan{N}/{images,cams,pair.txt}` (the test download).
    Test,
}

/// Which light(s) of the training images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DtuLight {
    /// One light for every sample (MVSNet's validation uses 3).
    Fixed(usize),
    /// Every light as its own sample (MVSNet's training: 7× the samples).
    All,
}

/// Where training-layout depth comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DtuDepthSource {
    /// `Depths/scan{N}_train/depth_map_{v:04d}.pfm`.
    Depths,
    /// `Depths_raw/scan{N}/depth_map_{v:04d}.pfm`, halved and cropped.
    DepthsRaw,
}

/// What to do when `Depths` maps are a quarter of the image size (160×128
/// for 640×512).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QuarterDepth {
    /// Nearest-upsample the depth to the image size (pixel (4x, 4y) carries
    /// exactly the depth of quarter pixel (x, y)).
    Upsample,
    /// Box-downsample the images to the depth size (and K with them).
    DownsampleImages,
}

/// Options of the DTU loader.
#[derive(Clone, Debug, PartialEq)]
pub struct DtuOptions {
    /// Dataset root.
    pub root: PathBuf,
    /// Train / Val / Test = the MVSNet scan lists; All = every scan found;
    /// Scenes = `scan{N}` or `{N}` names.
    pub split: Split,
    /// Folder layout.
    pub layout: DtuLayout,
    /// Sources per sample: the first N pair.txt entries (4 in RAMDepth).
    pub num_sources: usize,
    /// Light(s) of training-layout images.
    pub light: DtuLight,
    /// Depth source of the training layout.
    pub depth: DtuDepthSource,
    /// Handling of quarter-size depth maps.
    pub quarter_depth: QuarterDepth,
    /// Meaning of the 2-value depth line (MVSNet's DTU: min, interval).
    pub two_value_depth: TwoValueDepth,
}

impl DtuOptions {
    /// Training layout, light 3, `Depths` upsampled, first 4 sources.
    pub fn new(root: impl Into<PathBuf>, split: Split) -> Self {
        Self {
            root: root.into(),
            split,
            layout: DtuLayout::Training,
            num_sources: 4,
            light: DtuLight::Fixed(3),
            depth: DtuDepthSource::Depths,
            quarter_depth: QuarterDepth::Upsample,
            two_value_depth: TwoValueDepth::MVSNET,
        }
    }
}

#[derive(Clone, Debug)]
struct Entry {
    scan: u32,
    views: Vec<usize>,
    light: Option<usize>,
}

/// The DTU loader.
#[derive(Clone, Debug)]
pub struct Dtu {
    options: DtuOptions,
    entries: Vec<Entry>,
    dropped: DropReport,
}

/// `scan12` or `12` → 12.
fn scan_number(name: &str) -> Result<u32> {
    name.trim_start_matches("scan").trim_end_matches("_train").parse().map_err(|_| DataError::Invalid(format!("`{name}` is not a DTU scan name (scan{{N}})")))
}

impl Dtu {
    /// Reads the split and pair files. References with fewer sources than
    /// `num_sources` are left out and counted (once per scan) in
    /// [`Self::dropped`]; a split left with no sample is
    /// [`DataError::EmptySplit`].
    pub fn open(options: DtuOptions) -> Result<Self> {
        check_num_sources(options.num_sources)?;
        if let DtuLight::Fixed(l) = options.light {
            if l >= LIGHTS {
                return Err(DataError::Invalid(format!("DTU light {l} out of range 0..{LIGHTS}")));
            }
        }
        let root = &options.root;
        let training = options.layout == DtuLayout::Training;
        let scans: Vec<u32> = match &options.split {
            Split::Train => TRAIN_SCANS.to_vec(),
            Split::Val => VAL_SCANS.to_vec(),
            Split::Test => TEST_SCANS.to_vec(),
            Split::All => {
                let (dir, suffix) = if training { (root.join("Rectified"), "_train") } else { (root.clone(), "") };
                let names = list_dirs(&dir, |n| n.starts_with("scan") && n.ends_with(suffix) && scan_number(n).is_ok())?;
                let mut v: Vec<u32> = names.iter().map(|n| scan_number(n)).collect::<Result<_>>()?;
                v.sort_unstable();
                v
            }
            Split::Scenes(names) => names.iter().map(|n| scan_number(n)).collect::<Result<_>>()?,
        };
        let names: Vec<String> = scans.iter().map(|n| format!("scan{n}")).collect();
        check_scenes(
            root,
            &options.split,
            &names,
            |s| {
                if training {
                    root.join("Rectified").join(format!("{s}_train")).is_dir()
                } else {
                    root.join(s).is_dir()
                }
            },
        )?;
        let shared_pairs = if training { Some(read_pair(&root.join("Cameras").join("pair.txt"))?) } else { None };
        let lights: Vec<Option<usize>> = match (options.layout, options.light) {
            (DtuLayout::Test, _) => vec![None],
            (DtuLayout::Training, DtuLight::Fixed(l)) => vec![Some(l)],
            (DtuLayout::Training, DtuLight::All) => (0..LIGHTS).map(Some).collect(),
        };
        let mut entries = Vec::new();
        let mut dropped = DropReport::default();
        for &scan in &scans {
            let pairs: Vec<PairEntry> = match &shared_pairs {
                Some(p) => p.clone(),
                None => read_pair(&root.join(format!("scan{scan}")).join("pair.txt"))?,
            };
            for pair in &pairs {
                if pair.sources.len() < options.num_sources {
                    dropped.add(DropReason::FewPairSources { wanted: options.num_sources }, 1);
                    continue;
                }
                let views: Vec<usize> = std::iter::once(pair.reference).chain(pair.sources[..options.num_sources].iter().map(|s| s.0)).collect();
                for &light in &lights {
                    entries.push(Entry { scan, views: views.clone(), light });
                }
            }
        }
        check_not_empty(entries.len(), "DTU", root, &options.split, &dropped)?;
        Ok(Self { options, entries, dropped })
    }

    /// What [`Self::open`] left out of the split, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    /// The options it was opened with.
    pub fn options(&self) -> &DtuOptions {
        &self.options
    }

    fn image_path(&self, scan: u32, view: usize, light: Option<usize>) -> PathBuf {
        match self.options.layout {
            DtuLayout::Training => {
                self.options.root.join("Rectified").join(format!("scan{scan}_train")).join(format!("rect_{:03}_{}_r5000.png", view + 1, light.unwrap_or(0)))
            }
            DtuLayout::Test => self.options.root.join(format!("scan{scan}")).join("images").join(format!("{view:08}.jpg")),
        }
    }

    /// The cam of a view with K for the full-size image.
    fn cam(&self, scan: u32, view: usize) -> Result<Cam> {
        let root = &self.options.root;
        match self.options.layout {
            DtuLayout::Training => {
                let mut cam = read_cam(&root.join("Cameras").join("train").join(format!("{view:08}_cam.txt")), self.options.two_value_depth)?;
                cam.intrinsic = scale_intrinsics(&cam.intrinsic, TRAINING_CAM_SCALE, TRAINING_CAM_SCALE);
                Ok(cam)
            }
            DtuLayout::Test => read_cam(&root.join(format!("scan{scan}")).join("cams").join(format!("{view:08}_cam.txt")), self.options.two_value_depth),
        }
    }

    /// Depth of a view for an image of `image_wh`: at the image size, or at
    /// a quarter of it under [`QuarterDepth::DownsampleImages`].
    fn depth(&self, scan: u32, view: usize, image: &std::path::Path, image_wh: (usize, usize)) -> Result<DepthMap> {
        let root = &self.options.root;
        if self.options.layout == DtuLayout::Test {
            return Ok(DepthMap::empty(image_wh.0, image_wh.1));
        }
        match self.options.depth {
            DtuDepthSource::Depths => {
                let path = root.join("Depths").join(format!("scan{scan}_train")).join(format!("depth_map_{view:04}.pfm"));
                let pfm = read_depth_pfm(&path)?;
                let depth = DepthMap::from_raw(pfm.width, pfm.height, pfm.data);
                let dwh = (depth.width, depth.height);
                if dwh == image_wh {
                    Ok(depth)
                } else if (dwh.0.checked_mul(4), dwh.1.checked_mul(4)) == (Some(image_wh.0), Some(image_wh.1)) {
                    Ok(match self.options.quarter_depth {
                        QuarterDepth::Upsample => resize_depth(&depth, image_wh.0, image_wh.1),
                        QuarterDepth::DownsampleImages => depth,
                    })
                } else {
                    Err(DataError::SizeMismatch { depth: path, depth_size: dwh, image: image.to_path_buf(), image_size: image_wh })
                }
            }
            DtuDepthSource::DepthsRaw => {
                let path = root.join("Depths_raw").join(format!("scan{scan}")).join(format!("depth_map_{view:04}.pfm"));
                let pfm = read_depth_pfm(&path)?;
                let (x0, y0) = RAW_CROP_OFFSET;
                let (hw, hh) = (pfm.width / 2, pfm.height / 2);
                if hw < x0 + image_wh.0 || hh < y0 + image_wh.1 {
                    return Err(DataError::SizeMismatch { depth: path, depth_size: (pfm.width, pfm.height), image: image.to_path_buf(), image_size: image_wh });
                }
                // cv2.resize(INTER_NEAREST) to half size picks pixel (2x, 2y).
                let mut raw = Vec::with_capacity(image_wh.0 * image_wh.1);
                for y in 0..image_wh.1 {
                    for x in 0..image_wh.0 {
                        raw.push(pfm.data[2 * (y + y0) * pfm.width + 2 * (x + x0)]);
                    }
                }
                Ok(DepthMap::from_raw(image_wh.0, image_wh.1, raw))
            }
        }
    }
}

/// A one-channel (`Pf`) PFM: a three-channel one is not a depth map.
fn read_depth_pfm(path: &std::path::Path) -> Result<crate::formats::pfm::Pfm> {
    let pfm = read_pfm(path)?;
    if pfm.channels != 1 {
        return Err(DataError::format(path, "depth PFM must have one channel (Pf)"));
    }
    Ok(pfm)
}

impl MultiViewDataset for Dtu {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let e = &self.entries[index];
        SampleId {
            dataset: DatasetKind::Dtu,
            scene: format!("scan{}", e.scan),
            reference: ViewId::new(e.views[0]),
            sources: e.views[1..].iter().map(|&v| ViewId::new(v)).collect(),
            light: e.light,
        }
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let e = &self.entries[index];
        // Sizes from the headers first: the depth map is checked against the
        // reference's, every source's against it, and only then is any
        // image decoded.
        let ref_path = self.image_path(e.scan, e.views[0], e.light);
        let (iw, ih) = image_size(&ref_path)?;
        let depth = self.depth(e.scan, e.views[0], &ref_path, (iw, ih))?;
        let mut images: Vec<Image> = Vec::with_capacity(e.views.len());
        let (mut intrinsics, mut extrinsics) = (Vec::new(), Vec::new());
        for &v in &e.views {
            let path = self.image_path(e.scan, v, e.light);
            images.push(read_image_checked(&path, |w, h| same_size(&path, (w, h), (iw, ih)))?);
            let cam = self.cam(e.scan, v)?;
            intrinsics.push(cam.intrinsic);
            extrinsics.push(cam.extrinsic);
        }
        if (depth.width, depth.height) != (iw, ih) {
            // Quarter-size depth kept as is: bring the images and K to it.
            let (sx, sy) = (depth.width as f64 / iw as f64, depth.height as f64 / ih as f64);
            images = images.iter().map(|im| resize_image(im, depth.width, depth.height)).collect();
            intrinsics = intrinsics.iter().map(|k| scale_intrinsics(k, sx, sy)).collect();
        }
        let reference = images.remove(0);
        Ok(MultiViewSample { reference, sources: images, intrinsics, extrinsics, depth, scale: 1.0, id: self.sample_id(index) })
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let e = &self.entries[index];
        let path = self.image_path(e.scan, e.views[view], e.light);
        let wh = image_size(&path)?;
        self.depth(e.scan, e.views[view], &path, wh)
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

impl_burn_dataset!(Dtu);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_lists_are_disjoint_and_complete() {
        let mut all: Vec<u32> = TRAIN_SCANS.iter().chain(&VAL_SCANS).chain(&TEST_SCANS).copied().collect();
        all.sort_unstable();
        let n = all.len();
        all.dedup();
        assert_eq!(all.len(), n, "lists overlap");
        assert_eq!(n, 79 + 18 + 22);
    }

    #[test]
    fn scan_names() {
        assert_eq!(scan_number("scan12").unwrap(), 12);
        assert_eq!(scan_number("7").unwrap(), 7);
        assert_eq!(scan_number("scan3_train").unwrap(), 3);
        assert!(scan_number("scanx").is_err());
    }

    #[test]
    fn raw_depth_is_halved_then_cropped() {
        // A raw map whose value encodes its pixel: the loader must read raw
        // pixel (2·(x + 80), 2·(y + 44)) for output pixel (x, y).
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let (iw, ih) = (8usize, 6usize);
        let (rw, rh) = (2 * (iw + 80) + 2, 2 * (ih + 44) + 4);
        let raw: Vec<f32> = (0..rw * rh).map(|i| 1.0 + (i % rw) as f32 + 1000.0 * (i / rw) as f32).collect();
        crate::formats::pfm::write_pfm(&root.join("Depths_raw/scan2/depth_map_0000.pfm"), rw, rh, &raw).unwrap();
        crate::formats::raster::write_png(&root.join("Rectified/scan2_train/rect_001_3_r5000.png"), &Image::zeros(iw, ih), false).unwrap();
        std::fs::create_dir_all(root.join("Cameras")).unwrap();
        std::fs::write(root.join("Cameras/pair.txt"), "1\n0\n0\n").unwrap();
        let mut opts = DtuOptions::new(root, Split::Scenes(vec!["scan2".into()]));
        opts.depth = DtuDepthSource::DepthsRaw;
        opts.num_sources = 1;
        // A reference without sources is skipped: here that leaves nothing.
        match Dtu::open(opts.clone()) {
            Err(DataError::EmptySplit { dropped, .. }) => assert_eq!(dropped.count(DropReason::FewPairSources { wanted: 1 }), 1),
            other => panic!("{other:?}"),
        }
        std::fs::write(root.join("Cameras/pair.txt"), "2\n0\n0\n1\n1 0 1.0\n").unwrap();
        let dtu = Dtu::open(opts).unwrap();
        assert_eq!((dtu.len(), dtu.dropped().total()), (1, 1), "a reference without sources is skipped");
        let d = dtu.depth(2, 0, &root.join("Rectified/scan2_train/rect_001_3_r5000.png"), (iw, ih)).unwrap();
        for (x, y) in [(0, 0), (7, 5), (3, 2)] {
            let want = 1.0 + (2 * (x + 80)) as f32 + 1000.0 * (2 * (y + 44)) as f32;
            assert_eq!(d.values[y * iw + x], want);
        }
    }

    #[test]
    fn three_channel_depth_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let pfm = crate::formats::pfm::Pfm { width: 8, height: 6, channels: 3, data: vec![1.0; 8 * 6 * 3] };
        crate::error::write_bytes(&root.join("Depths/scan2_train/depth_map_0000.pfm"), &crate::formats::pfm::encode_pfm(&pfm, true)).unwrap();
        crate::formats::raster::write_png(&root.join("Rectified/scan2_train/rect_001_3_r5000.png"), &Image::zeros(8, 6), false).unwrap();
        std::fs::create_dir_all(root.join("Cameras")).unwrap();
        std::fs::write(root.join("Cameras/pair.txt"), "2\n0\n1 1 1.0\n1\n1 0 1.0\n").unwrap();
        let mut opts = DtuOptions::new(root, Split::Scenes(vec!["scan2".into()]));
        opts.num_sources = 1;
        let dtu = Dtu::open(opts).unwrap();
        let msg = dtu.depth(2, 0, &root.join("Rectified/scan2_train/rect_001_3_r5000.png"), (8, 6)).unwrap_err().to_string();
        assert!(msg.contains("depth_map_0000.pfm") && msg.contains("one channel"), "{msg}");
    }
}
