//! UnrealStereo4K: `{scene:05d}/Image{v}/{idx:05d}.png` (RGBA), disparity
//! `Disp{v}/{idx:05d}.npy` (f32 px at full resolution) or RAMDepth's
//! quarter-resolution `Disp{v}/{idx:05d}.png` (uint16, disparity × 256),
//! `Extrinsics{v}/{idx:05d}.txt` (K at 4K, 3×4 world-to-camera).
//! Depth = fx·B/disp, B = |t₀ₓ − t₁ₓ|.
//!
//! Splits are per frame (SMD-Nets' lists); they are not part of the
//! download, so `Split::{Train, Val, Test}` read `{train,val,test}.txt` at the
//! root (or `split_file`): one frame a line, any form naming the scene
//! first and the frame last, e.g. `00000/Image0/00990.png` or `00000 990`.

use std::path::{Path, PathBuf};

use super::{
    check_depth_size, check_not_empty, check_num_sources, check_scenes, image_size, impl_burn_dataset, join, list_dirs, same_size, DropReason, DropReport,
    MultiViewDataset, Split,
};
use crate::error::{read_text, DataError, Result};
use crate::formats::npy::read_npy;
use crate::formats::raster::{read_image_checked, read_png_u16_checked};
use crate::formats::unreal::{baseline, depth_from_disparity, depth_from_png_disparity, read_unreal_camera};
use crate::geometry::{scale_intrinsics, Mat3, Mat4};
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
use crate::transforms::{window_depth, window_image};

/// Which views make a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnrealProtocol {
    /// Reference = a listed frame (or, with `successor`, the frame after it,
    /// as RAMDepth's code actually does), sources = the N frames before the
    /// reference in the scene's frame order, all from one camera.
    Video {
        /// Target the successor of each listed frame.
        successor: bool,
    },
    /// One source: the other camera of the same frame.
    Stereo,
}

/// Which disparity files to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnrealDisparity {
    /// `Disp{v}/{idx}.npy`, f32 disparity at the image resolution;
    /// non-finite or ≤ 0 invalid.
    FullResNpy,
    /// `Disp{v}/{idx}.png`, uint16 disparity × 256 at the (quarter) image
    /// resolution; depth = fx·B/max(disp, 2), disp ≤ 1 (sky) invalid.
    QuarterPng,
}

/// Which intrinsics samples carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnrealIntrinsics {
    /// The files' K scaled to the images (see `file_k_scale`).
    FromFiles,
    /// RAMDepth's synthetic K = [[w/2, 0, w/2], [0, h/2, h/2], [0, 0, 1]] of
    /// the padded image, for faithful numbers (its fy is not the true one).
    RamDepthSynthetic,
}

/// Options of the UnrealStereo4K loader.
#[derive(Clone, Debug, PartialEq)]
pub struct UnrealOptions {
    /// Dataset root (holding `00000` … `00008`).
    pub root: PathBuf,
    /// Train/Val/Test = frame lists (see the module doc); All = every frame
    /// of every scene; Scenes = every frame of the named scenes.
    pub split: Split,
    /// Frame list overriding `{split}.txt` at the root.
    pub split_file: Option<PathBuf>,
    /// Video or stereo.
    pub protocol: UnrealProtocol,
    /// Sources of the video protocol (4 in RAMDepth); stereo always has 1.
    pub num_sources: usize,
    /// Camera of the reference (0 = left).
    pub camera: usize,
    /// Disparity files.
    pub disparity: UnrealDisparity,
    /// Intrinsics of the samples.
    pub intrinsics: UnrealIntrinsics,
    /// Factor from the files' K to the images; `None`: 1 for
    /// [`UnrealDisparity::FullResNpy`], ¼ for [`UnrealDisparity::QuarterPng`]
    /// (K is at 4K in both downloads).
    pub file_k_scale: Option<f64>,
    /// Edge-pad images bottom/right to a multiple of this (RAMDepth: 8, so
    /// 960×540 → 960×544); padded depth is invalid.
    pub pad_multiple: Option<usize>,
}

impl UnrealOptions {
    /// Full-resolution npy disparity, K from the files, 4 video sources.
    pub fn new(root: impl Into<PathBuf>, split: Split, protocol: UnrealProtocol) -> Self {
        Self {
            root: root.into(),
            split,
            split_file: None,
            protocol,
            num_sources: 4,
            camera: 0,
            disparity: UnrealDisparity::FullResNpy,
            intrinsics: UnrealIntrinsics::FromFiles,
            file_k_scale: None,
            pad_multiple: Some(8),
        }
    }

    /// RAMDepth's quarter-resolution copy as its code reads it.
    pub fn ramdepth_quarter(root: impl Into<PathBuf>, split: Split, protocol: UnrealProtocol) -> Self {
        Self { disparity: UnrealDisparity::QuarterPng, intrinsics: UnrealIntrinsics::RamDepthSynthetic, ..Self::new(root, split, protocol) }
    }

    fn k_scale(&self) -> f64 {
        self.file_k_scale.unwrap_or(match self.disparity {
            UnrealDisparity::FullResNpy => 1.0,
            UnrealDisparity::QuarterPng => 0.25,
        })
    }
}

/// Parses a frame list: (scene, frame) per line.
pub fn parse_frame_list(text: &str, path: &Path) -> Result<Vec<(String, usize)>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let numbers: Vec<&str> = line.split(|c: char| !c.is_ascii_alphanumeric()).filter(|t| !t.is_empty() && t.chars().all(|c| c.is_ascii_digit())).collect();
        if numbers.len() < 2 {
            return Err(DataError::parse(path, i + 1, format!("`{line}` does not name a scene and a frame")));
        }
        let scene: usize = numbers[0].parse().map_err(|_| DataError::parse(path, i + 1, "bad scene number"))?;
        let frame: usize = numbers[numbers.len() - 1].parse().map_err(|_| DataError::parse(path, i + 1, "bad frame number"))?;
        out.push((format!("{scene:05}"), frame));
    }
    Ok(out)
}

#[derive(Clone, Debug)]
struct Entry {
    scene: String,
    views: Vec<ViewId>,
}

/// The UnrealStereo4K loader.
#[derive(Clone, Debug)]
pub struct UnrealStereo4k {
    options: UnrealOptions,
    entries: Vec<Entry>,
    dropped: DropReport,
}

/// Sorted frame indices of a scene, from its `Image0` folder.
fn scene_frames(root: &Path, scene: &str) -> Result<Vec<usize>> {
    let dir = join(root, &[scene, "Image0"]);
    let mut frames = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))? {
        let name = entry.map_err(|e| DataError::io(&dir, e))?.file_name().to_string_lossy().to_string();
        if let Some(stem) = name.strip_suffix(".png") {
            if let Ok(f) = stem.parse() {
                frames.push(f);
            }
        }
    }
    frames.sort_unstable();
    Ok(frames)
}

impl UnrealStereo4k {
    /// Finds the split's frames. Video references with fewer than
    /// `num_sources` earlier frames (or no successor) are left out and
    /// counted in [`Self::dropped`]; a split left with no sample is
    /// [`DataError::EmptySplit`].
    pub fn open(options: UnrealOptions) -> Result<Self> {
        let stereo = options.protocol == UnrealProtocol::Stereo;
        if !stereo {
            check_num_sources(options.num_sources)?;
        }
        if options.camera > 1 {
            return Err(DataError::Invalid(format!("UnrealStereo4K camera {} out of range 0..2", options.camera)));
        }
        let root = &options.root;
        let is_scene = |n: &str| n.len() == 5 && n.chars().all(|c| c.is_ascii_digit());
        // (scene, Some(listed frames) or None for all frames).
        let selection: Vec<(String, Option<Vec<usize>>)> = match &options.split {
            Split::All => list_dirs(root, is_scene)?.into_iter().map(|s| (s, None)).collect(),
            Split::Scenes(names) => names
                .iter()
                .map(|n| n.parse::<usize>().map(|v| (format!("{v:05}"), None)).map_err(|_| DataError::Invalid(format!("`{n}` is not a scene number"))))
                .collect::<Result<_>>()?,
            split => {
                let path = options.split_file.clone().unwrap_or_else(|| root.join(format!("{}.txt", split.name())));
                let mut by_scene: Vec<(String, Option<Vec<usize>>)> = Vec::new();
                for (scene, frame) in parse_frame_list(&read_text(&path)?, &path)? {
                    match by_scene.iter_mut().find(|(s, _)| *s == scene) {
                        Some((_, Some(frames))) => frames.push(frame),
                        _ => by_scene.push((scene, Some(vec![frame]))),
                    }
                }
                by_scene
            }
        };
        let names: Vec<String> = selection.iter().map(|(s, _)| s.clone()).collect();
        check_scenes(root, &options.split, &names, |s| root.join(s).is_dir())?;
        let mut entries = Vec::new();
        let mut dropped = DropReport::default();
        for (scene, listed) in selection {
            let frames = scene_frames(root, &scene)?;
            let targets = listed.unwrap_or_else(|| frames.clone());
            for f in targets {
                let Ok(pos) = frames.binary_search(&f) else {
                    return Err(DataError::MissingFile { path: join(root, &[&scene, "Image0", &format!("{f:05}.png")]) });
                };
                let cam = options.camera;
                let views = match options.protocol {
                    UnrealProtocol::Stereo => vec![ViewId { index: f, camera: cam }, ViewId { index: f, camera: 1 - cam }],
                    UnrealProtocol::Video { successor } => {
                        let r = pos + usize::from(successor);
                        if r >= frames.len() {
                            dropped.add(DropReason::NoSuccessor, 1);
                            continue;
                        }
                        if r < options.num_sources {
                            dropped.add(DropReason::FewPreviousFrames { wanted: options.num_sources }, 1);
                            continue;
                        }
                        (0..=options.num_sources).map(|k| ViewId { index: frames[r - k], camera: cam }).collect()
                    }
                };
                entries.push(Entry { scene: scene.clone(), views });
            }
        }
        check_not_empty(entries.len(), "UnrealStereo4K", root, &options.split, &dropped)?;
        Ok(Self { options, entries, dropped })
    }

    /// What [`Self::open`] left out of the split, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    /// The options it was opened with.
    pub fn options(&self) -> &UnrealOptions {
        &self.options
    }

    fn file(&self, scene: &str, folder: &str, v: ViewId, ext: &str) -> PathBuf {
        join(&self.options.root, &[scene, &format!("{folder}{}", v.camera), &format!("{:05}.{ext}", v.index)])
    }

    /// Size after padding.
    fn padded(&self, w: usize, h: usize) -> (usize, usize) {
        match self.options.pad_multiple {
            Some(m) => (w.div_ceil(m) * m, h.div_ceil(m) * m),
            None => (w, h),
        }
    }

    /// K (at the padded image size) and E of a view.
    fn camera(&self, scene: &str, v: ViewId, image_wh: (usize, usize)) -> Result<(Mat3, Mat4)> {
        let cam = read_unreal_camera(&self.file(scene, "Extrinsics", v, "txt"))?;
        let k = match self.options.intrinsics {
            UnrealIntrinsics::FromFiles => scale_intrinsics(&cam.intrinsic, self.options.k_scale(), self.options.k_scale()),
            UnrealIntrinsics::RamDepthSynthetic => {
                let (w, h) = self.padded(image_wh.0, image_wh.1);
                let (w, h) = (w as f64, h as f64);
                [[w / 2.0, 0.0, w / 2.0], [0.0, h / 2.0, h / 2.0], [0.0, 0.0, 1.0]]
            }
        };
        Ok((k, cam.extrinsic))
    }

    /// Padded depth of a view whose image is `image_wh` and whose K is `k`.
    fn depth(&self, scene: &str, v: ViewId, k: &Mat3, image_wh: (usize, usize)) -> Result<DepthMap> {
        let frame = |camera| ViewId { index: v.index, camera };
        let e0 = read_unreal_camera(&self.file(scene, "Extrinsics", frame(0), "txt"))?.extrinsic;
        let e1 = read_unreal_camera(&self.file(scene, "Extrinsics", frame(1), "txt"))?.extrinsic;
        let b = baseline(&e0, &e1);
        let fx = k[0][0];
        let (w, h, raw) = match self.options.disparity {
            UnrealDisparity::FullResNpy => {
                let path = self.file(scene, "Disp", v, "npy");
                let array = read_npy(&path)?;
                let (w, h) = array.image_size(&path)?;
                check_depth_size(&path, (w, h), &self.file(scene, "Image", v, "png"), image_wh)?;
                let d = depth_from_disparity(&array.to_f32(), fx, b);
                (w, h, d)
            }
            UnrealDisparity::QuarterPng => {
                let path = self.file(scene, "Disp", v, "png");
                let image = self.file(scene, "Image", v, "png");
                let (w, h, raw) = read_png_u16_checked(&path, |w, h| check_depth_size(&path, (w, h), &image, image_wh))?;
                (w, h, depth_from_png_disparity(&raw, fx, b))
            }
        };
        let (pw, ph) = self.padded(w, h);
        Ok(window_depth(&DepthMap::from_raw(w, h, raw), 0, 0, pw, ph))
    }

    /// A view's image, padded; its header must say `image_wh`.
    fn image(&self, scene: &str, v: ViewId, image_wh: (usize, usize)) -> Result<Image> {
        let path = self.file(scene, "Image", v, "png");
        let img = read_image_checked(&path, |w, h| same_size(&path, (w, h), image_wh))?;
        let (pw, ph) = self.padded(img.width, img.height);
        Ok(if (pw, ph) == (img.width, img.height) { img } else { window_image(&img, 0, 0, pw, ph) })
    }
}

impl MultiViewDataset for UnrealStereo4k {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let e = &self.entries[index];
        SampleId { dataset: DatasetKind::UnrealStereo4k, scene: e.scene.clone(), reference: e.views[0], sources: e.views[1..].to_vec(), light: None }
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let e = &self.entries[index];
        // Sizes from the headers first: the depth map is checked against the
        // reference's, every source's against it, and only then is any
        // image decoded.
        let image_wh = image_size(&self.file(&e.scene, "Image", e.views[0], "png"))?;
        let (k0, _) = self.camera(&e.scene, e.views[0], image_wh)?;
        let depth = self.depth(&e.scene, e.views[0], &k0, image_wh)?;
        let mut images: Vec<Image> = Vec::with_capacity(e.views.len());
        let (mut intrinsics, mut extrinsics) = (Vec::new(), Vec::new());
        for &v in &e.views {
            images.push(self.image(&e.scene, v, image_wh)?);
            let (k, ext) = self.camera(&e.scene, v, image_wh)?;
            intrinsics.push(k);
            extrinsics.push(ext);
        }
        let reference = images.remove(0);
        Ok(MultiViewSample { reference, sources: images, intrinsics, extrinsics, depth, scale: 1.0, id: self.sample_id(index) })
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let e = &self.entries[index];
        let v = e.views[view];
        let image_wh = image_size(&self.file(&e.scene, "Image", v, "png"))?;
        let (k, _) = self.camera(&e.scene, v, image_wh)?;
        self.depth(&e.scene, v, &k, image_wh)
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

impl_burn_dataset!(UnrealStereo4k);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_lists_in_several_spellings() {
        let text = "00000/Image0/00990.png\r\n3 17\n\n00008\\Disp0\\00005.npy\n";
        let got = parse_frame_list(text, Path::new("test.txt")).unwrap();
        assert_eq!(got, vec![("00000".into(), 990), ("00003".into(), 17), ("00008".into(), 5)]);
        let msg = parse_frame_list("00000/a.png\n", Path::new("/u/test.txt")).unwrap_err().to_string();
        assert!(msg.starts_with("/u/test.txt:1:"), "{msg}");
    }
}
