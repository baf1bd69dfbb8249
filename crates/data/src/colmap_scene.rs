//! A user's posed photos as a COLMAP model (text or binary) plus its images folder:
//! per-view pinhole cameras, undistorted images, source selection, and
//! [`MultiViewSample`]s without ground truth for the existing transforms and
//! batcher (what `ramdepth predict` reads).

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::formats::colmap::{find_model, read_colmap_text, undistort_image, ColmapCamera, ColmapModel, ModelFormat};
use crate::formats::colmap_binary::read_colmap_binary;
use crate::formats::raster::read_image_checked;
use crate::geometry::{Mat3, Mat4};
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
use crate::synth::camera::Camera;
use crate::view_selection::{depth_from_centres, median_point_depth, select_sources, SourceCandidate, ViewSelectionOptions};

/// One posed image of a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapView {
    /// IMAGE_ID.
    pub image_id: u32,
    /// CAMERA_ID.
    pub camera_id: u32,
    /// NAME as images.txt gives it.
    pub name: String,
    /// The image file: the images folder joined with NAME.
    pub path: PathBuf,
    /// Pinhole K of the undistorted image, this crate's pixel convention.
    pub k: Mat3,
    /// World-to-camera extrinsic.
    pub extrinsic: Mat4,
    /// Width in pixels (the camera's WIDTH).
    pub width: usize,
    /// Height in pixels (the camera's HEIGHT).
    pub height: usize,
}

impl ColmapView {
    /// The view as a pinhole [`Camera`] (for view selection and fusion).
    pub fn camera(&self) -> Camera {
        Camera { k: self.k, e: self.extrinsic, width: self.width, height: self.height }
    }
}

/// A COLMAP scene: model and images, views in ascending IMAGE_ID.
#[derive(Clone, Debug)]
pub struct ColmapScene {
    name: String,
    model_dir: PathBuf,
    format: ModelFormat,
    images_dir: PathBuf,
    model: ColmapModel,
    views: Vec<ColmapView>,
}

impl ColmapScene {
    /// Reads the model of `model_dir` (the folder itself, or its `sparse/`
    /// or `sparse/0/`; text or binary, text preferred where a folder holds
    /// both, see [`find_model`]); image NAMEs are relative to `images_dir`.
    /// No image is read yet.
    pub fn open(model_dir: &Path, images_dir: &Path) -> Result<Self> {
        let (dir, format) = find_model(model_dir)?;
        let model = match format {
            ModelFormat::Text => read_colmap_text(&dir)?,
            ModelFormat::Binary => read_colmap_binary(&dir)?,
        };
        if model.images.is_empty() {
            return Err(DataError::Invalid(format!("COLMAP model {} lists no image", dir.display())));
        }
        let mut images: Vec<_> = model.images.iter().collect();
        images.sort_by_key(|i| i.id);
        let views = images
            .iter()
            .map(|im| {
                let cam = model.camera(im.camera_id).expect("the reader checks camera ids");
                ColmapView {
                    image_id: im.id,
                    camera_id: im.camera_id,
                    name: im.name.clone(),
                    path: images_dir.join(&im.name),
                    k: cam.pinhole_k(),
                    extrinsic: im.extrinsic(),
                    width: cam.width,
                    height: cam.height,
                }
            })
            .collect();
        // The scene's name: the folder holding the images folder (COLMAP's
        // usual `<scene>/images` + `<scene>/sparse`).
        let name = std::fs::canonicalize(images_dir)
            .ok()
            .and_then(|p| p.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "colmap".to_string());
        Ok(Self { name, model_dir: dir, format, images_dir: images_dir.to_path_buf(), model, views })
    }

    /// Scene name used in sample ids.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The folder the model was read from.
    pub fn model_dir(&self) -> &Path {
        &self.model_dir
    }

    /// Whether the model was read from text or binary files.
    pub fn model_format(&self) -> ModelFormat {
        self.format
    }

    /// The images folder.
    pub fn images_dir(&self) -> &Path {
        &self.images_dir
    }

    /// The model as read.
    pub fn model(&self) -> &ColmapModel {
        &self.model
    }

    /// The views, ascending IMAGE_ID.
    pub fn views(&self) -> &[ColmapView] {
        &self.views
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.views.len()
    }

    /// Whether there is no view (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Index of the view of an image NAME.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.views.iter().position(|v| v.name == name)
    }

    /// Every view as a pinhole camera.
    pub fn cameras(&self) -> Vec<Camera> {
        self.views.iter().map(ColmapView::camera).collect()
    }

    /// The COLMAP camera of view `i`.
    pub fn colmap_camera(&self, i: usize) -> &ColmapCamera {
        self.model.camera(self.views[i].camera_id).expect("the reader checks camera ids")
    }

    /// All sparse points (empty without points3D.txt).
    pub fn points(&self) -> Vec<[f64; 3]> {
        self.model.points.iter().map(|p| p.xyz).collect()
    }

    /// The sparse points whose track includes view `i`.
    pub fn points_seen_by(&self, i: usize) -> Vec<[f64; 3]> {
        let id = self.views[i].image_id;
        self.model.points.iter().filter(|p| p.track.iter().any(|(im, _)| *im == id)).map(|p| p.xyz).collect()
    }

    fn check_index(&self, i: usize) -> Result<()> {
        if i >= self.views.len() {
            return Err(DataError::Invalid(format!("view {i} out of range: the COLMAP scene {} has {} views", self.name, self.views.len())));
        }
        Ok(())
    }

    /// Loads and undistorts view `i`'s image. A listed image missing on disk
    /// is [`DataError::MissingFile`]; an image whose size is not its
    /// camera's is an error naming both.
    pub fn load_image(&self, i: usize) -> Result<Image> {
        self.check_index(i)?;
        let v = &self.views[i];
        let cam = self.colmap_camera(i);
        // The header's size against the camera's, before decoding.
        let img = read_image_checked(&v.path, |w, h| {
            if (w, h) == (cam.width, cam.height) {
                return Ok(());
            }
            Err(DataError::format(
                &v.path,
                format!(
                    "image is {w}×{h} but its camera {} in {} is {}×{} (resized after reconstruction?)",
                    cam.id,
                    self.model_dir.join(self.format.cameras_file()).display(),
                    cam.width,
                    cam.height
                ),
            ))
        })?;
        Ok(undistort_image(cam, &img))
    }

    /// Candidate sources of view `reference`, best first
    /// ([`crate::view_selection`]): scored at the median depth of the sparse
    /// points it observes, else of all points in its view, else at a depth
    /// from the camera centres. Empty when no view overlaps.
    pub fn select_sources(&self, reference: usize, options: &ViewSelectionOptions) -> Vec<SourceCandidate> {
        let cameras = self.cameras();
        let depth = median_point_depth(&cameras[reference], &self.points_seen_by(reference))
            .or_else(|| median_point_depth(&cameras[reference], &self.points()))
            .or_else(|| depth_from_centres(&cameras, reference));
        match depth {
            Some(d) => select_sources(&cameras, reference, d, options),
            None => Vec::new(),
        }
    }

    /// A sample of view `reference` with `sources` (view indices), images
    /// undistorted, depth [`DepthMap::empty`]: ready for the transforms and
    /// the batcher. All views must share one image size.
    pub fn sample(&self, reference: usize, sources: &[usize]) -> Result<MultiViewSample> {
        self.check_index(reference)?;
        for &s in sources {
            self.check_index(s)?;
            if s == reference {
                return Err(DataError::Invalid(format!("view {} ({}) cannot be its own source", s, self.views[s].name)));
            }
        }
        let r = &self.views[reference];
        for &s in sources {
            let v = &self.views[s];
            if (v.width, v.height) != (r.width, r.height) {
                return Err(DataError::Invalid(format!(
                    "source {} is {}×{} but reference {} is {}×{}: resize them to one size first",
                    v.name, v.width, v.height, r.name, r.width, r.height
                )));
            }
        }
        let reference_image = self.load_image(reference)?;
        let source_images = sources.iter().map(|&s| self.load_image(s)).collect::<Result<Vec<_>>>()?;
        let order: Vec<usize> = std::iter::once(reference).chain(sources.iter().copied()).collect();
        Ok(MultiViewSample {
            depth: DepthMap::empty(r.width, r.height),
            reference: reference_image,
            sources: source_images,
            intrinsics: order.iter().map(|&i| self.views[i].k).collect(),
            extrinsics: order.iter().map(|&i| self.views[i].extrinsic).collect(),
            scale: 1.0,
            id: SampleId {
                dataset: DatasetKind::Colmap,
                scene: self.name.clone(),
                reference: ViewId::new(r.image_id as usize),
                sources: sources.iter().map(|&s| ViewId::new(self.views[s].image_id as usize)).collect(),
                light: None,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::colmap::{write_colmap_text, CameraModel, ColmapImage};
    use crate::formats::pfm::read_pfm;
    use crate::formats::raster::{read_image, to_u8, write_png};
    use crate::geometry::{backproject, invert_rigid, project, transform_point, IDENTITY4};
    use crate::synth::{generate, write, Format, SynthConfig};

    fn small() -> SynthConfig {
        SynthConfig { scenes: 1, views: 5, width: 48, height: 36, supersample: 1, ..SynthConfig::default() }
    }

    #[test]
    fn colmap_synthetic_scene_round_trips_cameras_and_images() {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::Colmap, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let synth = &data.scenes[0];
        let root = dir.path().join(&synth.name);
        let scene = ColmapScene::open(&root, &root.join("images")).unwrap();
        assert_eq!(scene.model_dir(), root.join("sparse"));
        assert_eq!(scene.name(), synth.name);
        assert_eq!(scene.len(), 5);
        assert!(!scene.model().points.is_empty());
        for (v, s) in scene.views().iter().zip(&synth.views) {
            for r in 0..3 {
                for c in 0..3 {
                    assert!((v.k[r][c] - s.camera.k[r][c]).abs() < 1e-9, "K {:?} vs {:?}", v.k, s.camera.k);
                }
            }
            for r in 0..4 {
                for c in 0..4 {
                    assert!((v.extrinsic[r][c] - s.camera.e[r][c]).abs() < 1e-9, "E {:?} vs {:?}", v.extrinsic, s.camera.e);
                }
            }
            assert_eq!((v.width, v.height), (48, 36));
        }
        let img = scene.load_image(2).unwrap();
        let expected: Vec<f32> = synth.views[2].image.data.iter().map(|&x| f32::from(to_u8(x)) / 255.0).collect();
        assert_eq!(img.data, expected);
        // A sample for the existing pipeline.
        let sample = scene.sample(1, &[0, 3]).unwrap();
        sample.check().unwrap();
        assert_eq!(sample.depth.valid_count(), 0);
        assert_eq!(sample.extrinsics[2], scene.views()[3].extrinsic);
        assert_eq!(sample.id.to_string(), format!("colmap/{}/2 [1 4]", synth.name));
        assert!(scene.sample(1, &[1]).is_err());
        assert!(scene.sample(9, &[0]).unwrap_err().to_string().contains("out of range"));
        // Sparse points are on the surfaces: each projects into an image that
        // observes it at its ground-truth depth.
        let first = &scene.model().points[0];
        let (im, _) = first.track[0];
        let v = scene.views().iter().position(|v| v.image_id == im).unwrap();
        let p = transform_point(&scene.views()[v].extrinsic, first.xyz);
        let (u, vv) = project(&scene.views()[v].k, p).unwrap();
        let gt = &synth.views[v].depth;
        let z = f64::from(gt[(vv.round() as usize) * 48 + u.round() as usize]);
        assert!((z - p[2]).abs() < 1e-3 * z, "{z} vs {}", p[2]);
    }

    /// Relative differences between view A's ground truth reprojected into
    /// B and B's ground truth there (bilinear), for A's pixels landing in B;
    /// `shift` moves B's principal point (to show the test can fail).
    fn reprojection_errors(scene: &ColmapScene, root: &Path, a: usize, b: usize, shift: f64) -> Vec<f64> {
        let depth = |i: usize| {
            let stem = Path::new(&scene.views()[i].name).file_stem().unwrap().to_string_lossy().into_owned();
            let pfm = read_pfm(&root.join("depth_gt").join(format!("{stem}.pfm"))).unwrap();
            DepthMap::from_raw(pfm.width, pfm.height, pfm.data)
        };
        let (da, db) = (depth(a), depth(b));
        let (va, vb) = (&scene.views()[a], &scene.views()[b]);
        let mut kb = vb.k;
        kb[0][2] += shift;
        kb[1][2] += shift;
        let (k_inv, to_b) = (crate::geometry::invert3(&va.k).unwrap(), crate::geometry::mul4(&vb.extrinsic, &invert_rigid(&va.extrinsic)));
        let mut errors = Vec::new();
        for y in 0..va.height {
            for x in 0..va.width {
                let i = y * va.width + x;
                if !da.valid[i] {
                    continue;
                }
                let p = transform_point(&to_b, backproject(&k_inv, x as f64, y as f64, f64::from(da.values[i])));
                let Some((u, v)) = project(&kb, p) else { continue };
                if let Some(zb) = crate::fusion::sample_depth(&db, u, v) {
                    errors.push((zb - p[2]) / p[2]);
                }
            }
        }
        errors
    }

    #[test]
    fn colmap_ground_truth_depth_of_one_view_agrees_with_another_after_reprojection() {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::Colmap, &SynthConfig { width: 64, height: 48, ..small() }).unwrap();
        write(&data, dir.path()).unwrap();
        let root = dir.path().join(&data.scenes[0].name);
        let scene = ColmapScene::open(&root, &root.join("images")).unwrap();
        let b = scene.select_sources(0, &ViewSelectionOptions::default())[0].index;
        let errors = reprojection_errors(&scene, &root, 0, b, 0.0);
        let n = errors.len() as f64;
        let agree = errors.iter().filter(|e| e.abs() < 0.01).count() as f64;
        // Where B's surface is nearer, A's point is hidden in B; a point
        // clearly in front of B's surface would be a geometry error (only
        // depth edges, where the bilinear read mixes surfaces, give some).
        let in_front = errors.iter().filter(|e| **e > 0.01).count() as f64;
        let mut abs: Vec<f64> = errors.iter().map(|e| e.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let median = abs[abs.len() / 2];
        let shifted = {
            let mut s: Vec<f64> = reprojection_errors(&scene, &root, 0, b, 0.5).iter().map(|e| e.abs()).collect();
            s.sort_by(f64::total_cmp);
            s[s.len() / 2]
        };
        // Seen: 2694 landed, 1938 agree, 309 in front, median 4.5e-5, shifted 4.5e-3.
        assert!(n > 1000.0, "{n}");
        assert!(agree > 0.6 * n && in_front < 0.15 * n, "{agree} agree, {in_front} in front of {n}");
        // Half a pixel of principal point (COLMAP's vs this crate's pixel
        // centre) is visible: the convention is right.
        assert!(median < 2e-4 && shifted > 10.0 * median, "median {median:e}, half-pixel shift {shifted:e}");
    }

    #[test]
    fn colmap_scene_selects_overlapping_sources_best_first() {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::Colmap, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let root = dir.path().join(&data.scenes[0].name);
        let scene = ColmapScene::open(&root.join("sparse"), &root.join("images")).unwrap();
        for r in 0..scene.len() {
            let ranked = scene.select_sources(r, &ViewSelectionOptions::default());
            assert!(!ranked.is_empty() && ranked.iter().all(|s| s.index != r && s.score > 0.0));
            assert!(ranked.windows(2).all(|w| w[0].score >= w[1].score));
            assert!(!scene.points_seen_by(r).is_empty());
        }
    }

    fn one_view_model(dir: &Path, camera: ColmapCamera, name: &str) {
        let image = ColmapImage::from_extrinsic(1, camera.id, name, &IDENTITY4);
        write_colmap_text(dir, &ColmapModel { cameras: vec![camera], images: vec![image], points: vec![] }).unwrap();
    }

    fn ramp(w: usize, h: usize) -> Image {
        let mut img = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                *img.at_mut(0, x, y) = x as f32 / w as f32;
                *img.at_mut(1, x, y) = y as f32 / h as f32;
                *img.at_mut(2, x, y) = 0.5;
            }
        }
        img
    }

    #[test]
    fn colmap_missing_image_and_wrong_size_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let cam = ColmapCamera { id: 3, model: CameraModel::Pinhole, width: 40, height: 30, params: vec![30.0, 30.0, 20.0, 15.0] };
        one_view_model(&dir.path().join("sparse/0"), cam, "sub/a.png");
        let scene = ColmapScene::open(dir.path(), &dir.path().join("images")).unwrap();
        assert_eq!(scene.model_dir(), dir.path().join("sparse/0"));
        let missing = dir.path().join("images/sub/a.png");
        assert!(matches!(scene.load_image(0), Err(DataError::MissingFile { path }) if path == missing));
        write_png(&missing, &ramp(41, 30), false).unwrap();
        let msg = scene.load_image(0).unwrap_err().to_string();
        assert!(msg.contains("a.png") && msg.contains("41×30") && msg.contains("40×30") && msg.contains("camera 3"), "{msg}");
        write_png(&missing, &ramp(40, 30), false).unwrap();
        assert_eq!(scene.load_image(0).unwrap().width, 40);
        // No source overlaps a lone view.
        assert!(scene.select_sources(0, &ViewSelectionOptions::default()).is_empty());
    }

    #[test]
    fn colmap_distorted_images_are_undistorted_on_load() {
        let dir = tempfile::tempdir().unwrap();
        let cam = ColmapCamera { id: 1, model: CameraModel::SimpleRadial, width: 40, height: 30, params: vec![30.0, 20.0, 15.0, -0.1] };
        one_view_model(dir.path(), cam.clone(), "a.png");
        write_png(&dir.path().join("images/a.png"), &ramp(40, 30), false).unwrap();
        let scene = ColmapScene::open(dir.path(), &dir.path().join("images")).unwrap();
        let raw = read_image(&dir.path().join("images/a.png")).unwrap();
        let img = scene.load_image(0).unwrap();
        assert_eq!(img, undistort_image(&cam, &raw));
        assert_ne!(img, raw);
        assert_eq!(scene.views()[0].k, [[30.0, 0.0, 19.5], [0.0, 30.0, 14.5], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn colmap_binary_model_of_the_synthetic_scene_loads_as_the_text_one() {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::Colmap, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let root = dir.path().join(&data.scenes[0].name);
        let text = ColmapScene::open(&root, &root.join("images")).unwrap();
        assert_eq!(text.model_format(), ModelFormat::Text);
        // The same scene with only a binary model (COLMAP's default output).
        let bin_root = dir.path().join("binary");
        crate::formats::colmap_binary::write_colmap_binary(&bin_root.join("sparse/0"), &crate::synth::colmap::model(&data.scenes[0])).unwrap();
        let binary = ColmapScene::open(&bin_root, &root.join("images")).unwrap();
        assert_eq!((binary.model_format(), binary.model_dir()), (ModelFormat::Binary, bin_root.join("sparse/0").as_path()));
        assert_eq!(binary.model(), text.model());
        assert_eq!(binary.views(), text.views());
        assert_eq!(binary.load_image(1).unwrap(), text.load_image(1).unwrap());
        // Where one folder holds both, the text model is read.
        let mut other = text.model().clone();
        other.points.clear();
        crate::formats::colmap_binary::write_colmap_binary(&root.join("sparse"), &other).unwrap();
        let both = ColmapScene::open(&root, &root.join("images")).unwrap();
        assert_eq!((both.model_format(), both.model()), (ModelFormat::Text, text.model()));
        // A binary camera file's size error names that file.
        let mut small_cam = other.clone();
        small_cam.cameras[0].width -= 1;
        crate::formats::colmap_binary::write_colmap_binary(&bin_root, &small_cam).unwrap();
        let msg = ColmapScene::open(&bin_root, &root.join("images")).unwrap().load_image(0).unwrap_err().to_string();
        assert!(msg.contains("cameras.bin") && msg.contains("47×36"), "{msg}");
    }
}
