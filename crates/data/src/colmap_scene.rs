//! A user's posed photos as a pinhole scene: a COLMAP model (text or binary)
//! plus its images folder, a nerfstudio / instant-ngp `transforms.json`, or
//! a posed video folder (`K.txt`, `poses.txt`, frames); per-view pinhole
//! cameras, undistorted images, optional ground-truth depth, source
//! selection, and [`MultiViewSample`]s for the existing transforms and
//! batcher (what `ramdepth predict` reads). Every input is held as a COLMAP
//! model, so the undistortion and the view selection are COLMAP's for all.

use std::path::{Path, PathBuf};

use crate::datasets::check_depth_size;
use crate::error::{read_text, DataError, Result};
use crate::formats::colmap::{
    find_model, read_colmap_text, undistort_depth, undistort_image, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, ModelFormat, CAMERAS_TXT, IMAGES_TXT,
};
use crate::formats::colmap_binary::{read_colmap_binary, CAMERAS_BIN, IMAGES_BIN};
use crate::formats::posed_video::{parse_k_txt, parse_poses_txt, DEPTH_UNIT, K_TXT, POSES_TXT};
use crate::formats::raster::{image_dimensions, read_image_checked};
use crate::formats::transforms_json::{read_transforms, IMAGE_EXTENSIONS, TRANSFORMS_JSON};
use crate::geometry::{invert_rigid, scale_intrinsics, Mat3, Mat4};
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
use crate::synth::camera::Camera;
use crate::transforms::{resize_depth, resize_image, window_depth, window_image};
use crate::view_selection::{depth_from_centres, median_point_depth, select_sources, SourceCandidate, ViewSelectionOptions};

/// One posed image of a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapView {
    /// IMAGE_ID (transforms.json: frame index + 1; posed video: frame index + 1).
    pub image_id: u32,
    /// CAMERA_ID.
    pub camera_id: u32,
    /// NAME as images.txt gives it (transforms.json: `file_path` with its
    /// extension; posed video: the frame's file name).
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

/// What a scene was read from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneInput {
    /// A COLMAP model, text or binary.
    Colmap(ModelFormat),
    /// A nerfstudio / instant-ngp `transforms.json`.
    Transforms,
    /// A posed video folder: frames, `K.txt`, `poses.txt`.
    PosedVideo,
}

impl SceneInput {
    /// The dataset kind of its samples.
    pub fn dataset(self) -> DatasetKind {
        match self {
            SceneInput::Colmap(_) => DatasetKind::Colmap,
            SceneInput::Transforms => DatasetKind::Nerfstudio,
            SceneInput::PosedVideo => DatasetKind::PosedVideo,
        }
    }

    /// What it is, for messages.
    pub fn describe(self) -> &'static str {
        match self {
            SceneInput::Colmap(ModelFormat::Text) => "a COLMAP text model",
            SceneInput::Colmap(ModelFormat::Binary) => "a COLMAP binary model",
            SceneInput::Transforms => "a nerfstudio / instant-ngp transforms.json",
            SceneInput::PosedVideo => "a posed video folder with K.txt and poses.txt",
        }
    }
}

/// A view's ground-truth depth file: 16-bit PNG, `.npy`, `.exr` or `.pfm`,
/// `unit` metres (scene units) per stored unit.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthFile {
    /// The file.
    pub path: PathBuf,
    /// The factor that turns stored values into depth.
    pub unit: f64,
}

/// How a source image of another size than its reference's is brought to
/// the reference's size (see [`ColmapScene::sample`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SizeFit {
    /// Already the size.
    Same,
    /// Cropped or edge-padded at the bottom and right: K unchanged, no
    /// resampling (each side within 8 pixels or 1/16 of the reference's,
    /// whichever is more: undistorted images as `colmap image_undistorter`
    /// writes them).
    Window,
    /// Resized, K's rows scaled (any larger difference).
    Resize,
}

impl SizeFit {
    /// How a `from` image is brought to `to`.
    pub fn between(from: (usize, usize), to: (usize, usize)) -> Self {
        let close = |a: usize, b: usize| a.abs_diff(b) <= (b / 16).max(8);
        if from == to {
            SizeFit::Same
        } else if close(from.0, to.0) && close(from.1, to.1) {
            SizeFit::Window
        } else {
            SizeFit::Resize
        }
    }

    /// The image and K of a view brought to `to`.
    pub fn image(self, image: &Image, k: &Mat3, to: (usize, usize)) -> (Image, Mat3) {
        match self {
            SizeFit::Same => (image.clone(), *k),
            SizeFit::Window => (window_image(image, 0, 0, to.0, to.1), *k),
            SizeFit::Resize => (resize_image(image, to.0, to.1), scale_intrinsics(k, to.0 as f64 / image.width as f64, to.1 as f64 / image.height as f64)),
        }
    }

    /// A depth map brought to `to` as [`Self::image`] brings its image
    /// (nearest when resizing; padding is invalid).
    pub fn depth(self, depth: &DepthMap, to: (usize, usize)) -> DepthMap {
        match self {
            SizeFit::Same => depth.clone(),
            SizeFit::Window => window_depth(depth, 0, 0, to.0, to.1),
            SizeFit::Resize => resize_depth(depth, to.0, to.1),
        }
    }
}

/// A scene: the cameras as a COLMAP model, and the images; views in
/// ascending IMAGE_ID.
#[derive(Clone, Debug)]
pub struct ColmapScene {
    name: String,
    model_dir: PathBuf,
    input: SceneInput,
    cameras_file: PathBuf,
    images_dir: PathBuf,
    model: ColmapModel,
    views: Vec<ColmapView>,
    depth: Vec<Option<DepthFile>>,
    unposed: usize,
}

/// The scene's name: the last component of `dir` (canonicalised), else `fallback`.
fn folder_name(dir: &Path, fallback: &str) -> String {
    std::fs::canonicalize(dir).ok().and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())).unwrap_or_else(|| fallback.to_string())
}

/// `file_path` without leading `./`; where no such file exists, with the
/// first of [`IMAGE_EXTENSIONS`] appended that does (the NeRF Blender files
/// leave it out); `None` when neither exists and the name has no extension.
fn resolve_image(dir: &Path, file_path: &str) -> Option<String> {
    let mut name = file_path.replace('\\', "/");
    while let Some(rest) = name.strip_prefix("./") {
        name = rest.to_string();
    }
    if dir.join(&name).is_file() {
        return Some(name);
    }
    if let Some(found) = IMAGE_EXTENSIONS.iter().map(|e| format!("{name}.{e}")).find(|n| dir.join(n).is_file()) {
        return Some(found);
    }
    // With an extension, a missing image is named when it is loaded.
    Path::new(&name).extension().is_some().then_some(name)
}

/// Whether a file name is a PNG or JPEG image.
fn is_image(name: &str) -> bool {
    Path::new(name).extension().is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_string_lossy().as_ref()))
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
        // The scene's name: the folder holding the images folder (COLMAP's
        // usual `<scene>/images` + `<scene>/sparse`).
        let name = std::fs::canonicalize(images_dir)
            .ok()
            .and_then(|p| p.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "colmap".to_string());
        let cameras_file = dir.join(format.cameras_file());
        let depth = vec![None; model.images.len()];
        Ok(Self::from_model(name, dir, SceneInput::Colmap(format), cameras_file, images_dir, model, depth, 0))
    }

    #[allow(clippy::too_many_arguments)]
    fn from_model(
        name: String,
        model_dir: PathBuf,
        input: SceneInput,
        cameras_file: PathBuf,
        images_dir: &Path,
        model: ColmapModel,
        mut depth_of_image: Vec<Option<DepthFile>>,
        unposed: usize,
    ) -> Self {
        let mut order: Vec<usize> = (0..model.images.len()).collect();
        order.sort_by_key(|&i| model.images[i].id);
        let views = order
            .iter()
            .map(|&i| {
                let im = &model.images[i];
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
        let depth = order.iter().map(|&i| depth_of_image[i].take()).collect();
        Self { name, model_dir, input, cameras_file, images_dir: images_dir.to_path_buf(), model, views, depth, unposed }
    }

    /// Reads a nerfstudio / instant-ngp `transforms.json` (see
    /// [`crate::formats::transforms_json`]); images and depth files are
    /// relative to its folder. Reads the headers of images whose size the
    /// file does not give, and the sparse points of `ply_file_path`.
    pub fn open_transforms(path: &Path) -> Result<Self> {
        let t = read_transforms(path)?;
        let dir = path.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
        let (mut cameras, mut images, mut depth) = (Vec::new(), Vec::new(), Vec::new());
        for (i, frame) in t.frames.iter().enumerate() {
            let id = u32::try_from(i + 1).map_err(|_| DataError::format(path, "more than 2³² frames"))?;
            let name = resolve_image(&dir, &frame.file_path).ok_or_else(|| {
                DataError::format(
                    path,
                    format!(
                        "`{}.file_path`: no image {} (tried the extensions {})",
                        frame.key,
                        dir.join(&frame.file_path).display(),
                        IMAGE_EXTENSIONS.join(", ")
                    ),
                )
            })?;
            let size = if frame.needs_image_size() { Some(image_dimensions(&dir.join(&name))?) } else { None };
            cameras.push(frame.camera(id, size, path)?);
            images.push(ColmapImage::from_extrinsic(id, id, name, &frame.extrinsic()));
            depth.push(frame.depth_file_path.as_ref().map(|d| DepthFile { path: dir.join(d), unit: t.depth_unit_scale_factor }));
        }
        let points = match &t.ply_file_path {
            Some(ply) => {
                let (xyz, rgb) = crate::formats::ply::read_ply(&dir.join(ply))?;
                xyz.iter()
                    .zip(&rgb)
                    .enumerate()
                    .map(|(i, (p, c))| ColmapPoint { id: i as u64 + 1, xyz: p.map(f64::from), rgb: *c, error: 0.0, track: Vec::new() })
                    .collect()
            }
            None => Vec::new(),
        };
        let model = ColmapModel { cameras, images, points };
        Ok(Self::from_model(folder_name(&dir, "transforms"), path.to_path_buf(), SceneInput::Transforms, path.to_path_buf(), &dir, model, depth, 0))
    }

    /// Reads a posed video folder (see [`crate::formats::posed_video`]):
    /// frames in `images/` (else the folder itself) sorted by name, frame i
    /// posed by line i of `poses.txt`, one camera `K.txt` of the first
    /// frame's size, depth from `depth/<frame stem>.png` where it exists.
    /// Frames whose pose is not finite (lost tracking) are left out
    /// ([`Self::unposed`]).
    pub fn open_posed_video(dir: &Path) -> Result<Self> {
        let (k_path, poses_path) = (dir.join(K_TXT), dir.join(POSES_TXT));
        let k = parse_k_txt(&read_text(&k_path)?, &k_path)?;
        let poses = parse_poses_txt(&read_text(&poses_path)?, &poses_path)?;
        let frames_dir = if dir.join("images").is_dir() { dir.join("images") } else { dir.to_path_buf() };
        let mut frames = Vec::new();
        for entry in std::fs::read_dir(&frames_dir).map_err(|e| DataError::io(&frames_dir, e))? {
            let entry = entry.map_err(|e| DataError::io(&frames_dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if is_image(&name) && entry.path().is_file() {
                frames.push(name);
            }
        }
        frames.sort();
        if frames.is_empty() {
            return Err(DataError::Invalid(format!("{}: no frame (PNG or JPEG image) in the posed video", frames_dir.display())));
        }
        if frames.len() != poses.len() {
            // Named where the pairing breaks: the first frame without a pose,
            // or the first pose line without a frame.
            let first = match frames.get(poses.len()) {
                Some(frame) => format!("{frame} (frame {}) is the first without one", poses.len() + 1),
                None => format!("line {} on has no frame", frames.len() + 1),
            };
            return Err(DataError::format(
                &poses_path,
                format!(
                    "{} pose(s) for {} frame(s) in {}: frame i (in name order) takes the pose of line i, and {first}",
                    poses.len(),
                    frames.len(),
                    frames_dir.display()
                ),
            ));
        }
        let (w, h) = image_dimensions(&frames_dir.join(&frames[0]))?;
        let camera = ColmapCamera::from_pinhole_k(1, w, h, &k);
        let depth_dir = dir.join("depth");
        let (mut images, mut depth, mut unposed) = (Vec::new(), Vec::new(), 0);
        for (i, (name, pose)) in frames.iter().zip(&poses).enumerate() {
            let Some(pose) = pose else {
                unposed += 1;
                continue;
            };
            let id = u32::try_from(i + 1).map_err(|_| DataError::format(&poses_path, "more than 2³² frames"))?;
            images.push(ColmapImage::from_extrinsic(id, 1, name.clone(), &invert_rigid(pose)));
            let stem = Path::new(name).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let d = depth_dir.join(format!("{stem}.png"));
            depth.push(d.is_file().then_some(DepthFile { path: d, unit: DEPTH_UNIT }));
        }
        if images.is_empty() {
            return Err(DataError::format(&poses_path, "no frame has a finite pose"));
        }
        let model = ColmapModel { cameras: vec![camera], images, points: Vec::new() };
        Ok(Self::from_model(folder_name(dir, "video"), dir.to_path_buf(), SceneInput::PosedVideo, k_path, &frames_dir, model, depth, unposed))
    }

    /// Whether `path` holds an input [`Self::detect`] reads (by file names
    /// alone: nothing is parsed).
    pub fn holds_input(path: &Path) -> bool {
        (path.is_file() && path.extension().is_some_and(|e| e == "json"))
            || path.join(TRANSFORMS_JSON).is_file()
            || (path.join(K_TXT).is_file() && path.join(POSES_TXT).is_file())
            || find_model(path).is_ok()
    }

    /// Opens whatever `path` holds, looked for in this order: a
    /// `transforms.json` (the file itself, or in the folder), a posed video
    /// (`K.txt` and `poses.txt` in the folder), a COLMAP model (in the
    /// folder, its `sparse/` or `sparse/0/`) whose images are `images`, else
    /// the first `images/` folder found in the model's folder or its two
    /// parents. An error lists what was looked for.
    pub fn detect(path: &Path, images: Option<&Path>) -> Result<Self> {
        if !path.exists() {
            return Err(DataError::MissingFile { path: path.to_path_buf() });
        }
        let only_colmap = |what: SceneInput| match images {
            Some(i) => Err(DataError::Invalid(format!(
                "{} is {}: an images folder ({}) is only taken with a COLMAP model",
                path.display(),
                what.describe(),
                i.display()
            ))),
            None => Ok(()),
        };
        if path.is_file() {
            if path.extension().is_some_and(|e| e == "json") {
                only_colmap(SceneInput::Transforms)?;
                return Self::open_transforms(path);
            }
            return Err(DataError::Invalid(format!(
                "{}: a file but not a transforms.json; give a folder holding a COLMAP model, a transforms.json or a posed video",
                path.display()
            )));
        }
        if path.join(TRANSFORMS_JSON).is_file() {
            only_colmap(SceneInput::Transforms)?;
            return Self::open_transforms(&path.join(TRANSFORMS_JSON));
        }
        if path.join(K_TXT).is_file() && path.join(POSES_TXT).is_file() {
            only_colmap(SceneInput::PosedVideo)?;
            return Self::open_posed_video(path);
        }
        if find_model(path).is_ok() {
            let images =
                match images {
                    Some(i) => i.to_path_buf(),
                    None => path.ancestors().take(3).map(|d| d.join("images")).find(|d| d.is_dir()).ok_or_else(|| {
                        DataError::Invalid(format!("{}: a COLMAP model but no images folder beside it; pass the images folder", path.display()))
                    })?,
                };
            return Self::open(path, &images);
        }
        Err(DataError::Invalid(format!(
            "{}: no posed photos found; looked for {TRANSFORMS_JSON} (nerfstudio / instant-ngp), {K_TXT} with {POSES_TXT} (a posed video), \
             and a COLMAP model ({CAMERAS_TXT} and {IMAGES_TXT}, or {CAMERAS_BIN} and {IMAGES_BIN}) in the folder, its sparse/ or sparse/0/",
            path.display()
        )))
    }

    /// Scene name used in sample ids.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The folder the COLMAP model was read from (a transforms.json: the
    /// file; a posed video: its folder).
    pub fn model_dir(&self) -> &Path {
        &self.model_dir
    }

    /// What the scene was read from.
    pub fn input(&self) -> SceneInput {
        self.input
    }

    /// Whether a COLMAP model was read from text or binary files (`None`
    /// for the other inputs).
    pub fn model_format(&self) -> Option<ModelFormat> {
        match self.input {
            SceneInput::Colmap(f) => Some(f),
            _ => None,
        }
    }

    /// The images folder.
    pub fn images_dir(&self) -> &Path {
        &self.images_dir
    }

    /// The model as read (or converted).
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

    /// Posed video frames left out for a non-finite pose.
    pub fn unposed(&self) -> usize {
        self.unposed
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

    /// The ground-truth depth file of view `i`, if the input has one.
    pub fn depth_file(&self, i: usize) -> Option<&DepthFile> {
        self.depth[i].as_ref()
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
            return Err(DataError::Invalid(format!("view {i} out of range: the scene {} has {} views", self.name, self.views.len())));
        }
        Ok(())
    }

    /// Where the size of view `i` comes from, for messages.
    fn size_source(&self, i: usize) -> String {
        let cam = self.colmap_camera(i);
        match self.input {
            SceneInput::Colmap(_) => format!("its camera {} in {}", cam.id, self.cameras_file.display()),
            SceneInput::Transforms => format!("`frames[{}]` of {}", self.views[i].image_id - 1, self.cameras_file.display()),
            SceneInput::PosedVideo => format!("the first frame's, which {} is for,", self.cameras_file.display()),
        }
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
                format!("image is {w}×{h} but {} is {}×{} (resized after reconstruction?)", self.size_source(i), cam.width, cam.height),
            ))
        })?;
        Ok(undistort_image(cam, &img))
    }

    /// Loads view `i`'s ground-truth depth (`None` without a depth file),
    /// undistorted as its image is (nearest): 16-bit PNG, `.npy`, `.exr`
    /// or `.pfm` times the file's unit, 0 and non-finite values invalid. A
    /// depth map of another size than its image is
    /// [`DataError::SizeMismatch`].
    pub fn load_depth(&self, i: usize) -> Result<Option<DepthMap>> {
        self.check_index(i)?;
        let Some(file) = &self.depth[i] else { return Ok(None) };
        let (v, cam, path) = (&self.views[i], self.colmap_camera(i), &file.path);
        let expected = (cam.width, cam.height);
        let check = |w: usize, h: usize| check_depth_size(path, (w, h), &v.path, expected);
        let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
        let (w, h, raw): (usize, usize, Vec<f32>) = match ext.as_str() {
            "png" => {
                let (w, h, raw) = crate::formats::raster::read_png_u16_checked(path, check)?;
                (w, h, raw.iter().map(|&x| (f64::from(x) * file.unit) as f32).collect())
            }
            "npy" => {
                let a = crate::formats::npy::read_npy(path)?;
                let (w, h) = a.image_size(path)?;
                check(w, h)?;
                (w, h, a.to_f32().iter().map(|&x| (f64::from(x) * file.unit) as f32).collect())
            }
            "exr" => {
                let (w, h, raw) = crate::formats::exr::read_exr_depth(path)?;
                check(w, h)?;
                (w, h, raw.iter().map(|&x| (f64::from(x) * file.unit) as f32).collect())
            }
            "pfm" => {
                let pfm = crate::formats::pfm::read_pfm(path)?;
                if pfm.channels != 1 {
                    return Err(DataError::format(path, format!("expected a single-channel depth PFM, found {} channels", pfm.channels)));
                }
                check(pfm.width, pfm.height)?;
                (pfm.width, pfm.height, pfm.data.iter().map(|&x| (f64::from(x) * file.unit) as f32).collect())
            }
            other => return Err(DataError::format(path, format!("unknown depth file type `.{other}` (expected .png, .npy, .exr or .pfm)"))),
        };
        Ok(Some(undistort_depth(cam, &DepthMap::from_raw(w, h, raw))))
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

    /// How view `source` is brought to view `reference`'s size in a sample.
    pub fn size_fit(&self, source: usize, reference: usize) -> SizeFit {
        let (s, r) = (&self.views[source], &self.views[reference]);
        SizeFit::between((s.width, s.height), (r.width, r.height))
    }

    /// The id of the sample of `reference` with `sources` (no I/O).
    pub fn sample_id(&self, reference: usize, sources: &[usize]) -> SampleId {
        SampleId {
            dataset: self.input.dataset(),
            scene: self.name.clone(),
            reference: ViewId::new(self.views[reference].image_id as usize),
            sources: sources.iter().map(|&s| ViewId::new(self.views[s].image_id as usize)).collect(),
            light: None,
        }
    }

    /// A sample of view `reference` with `sources` (view indices), images
    /// undistorted, depth [`DepthMap::empty`]: ready for the transforms and
    /// the batcher. The sample has the reference's size; a source of
    /// another size is brought to it ([`SizeFit`]): within 8 pixels or 1/16
    /// of each side (undistorted images a few pixels apart) cropped or edge-padded at the
    /// bottom and right, which leaves its K exact and its pixels unresampled;
    /// beyond, resized with K scaled.
    pub fn sample(&self, reference: usize, sources: &[usize]) -> Result<MultiViewSample> {
        self.check_index(reference)?;
        for &s in sources {
            self.check_index(s)?;
            if s == reference {
                return Err(DataError::Invalid(format!("view {} ({}) cannot be its own source", s, self.views[s].name)));
            }
        }
        let r = &self.views[reference];
        let size = (r.width, r.height);
        let reference_image = self.load_image(reference)?;
        let (mut source_images, mut intrinsics) = (Vec::new(), vec![r.k]);
        for &s in sources {
            let (image, k) = self.size_fit(s, reference).image(&self.load_image(s)?, &self.views[s].k, size);
            source_images.push(image);
            intrinsics.push(k);
        }
        let order: Vec<usize> = std::iter::once(reference).chain(sources.iter().copied()).collect();
        Ok(MultiViewSample {
            depth: DepthMap::empty(r.width, r.height),
            reference: reference_image,
            sources: source_images,
            intrinsics,
            extrinsics: order.iter().map(|&i| self.views[i].extrinsic).collect(),
            scale: 1.0,
            id: self.sample_id(reference, sources),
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
        assert_eq!(text.model_format(), Some(ModelFormat::Text));
        // The same scene with only a binary model (COLMAP's default output).
        let bin_root = dir.path().join("binary");
        crate::formats::colmap_binary::write_colmap_binary(&bin_root.join("sparse/0"), &crate::synth::colmap::model(&data.scenes[0])).unwrap();
        let binary = ColmapScene::open(&bin_root, &root.join("images")).unwrap();
        assert_eq!((binary.model_format(), binary.model_dir()), (Some(ModelFormat::Binary), bin_root.join("sparse/0").as_path()));
        assert_eq!(binary.model(), text.model());
        assert_eq!(binary.views(), text.views());
        assert_eq!(binary.load_image(1).unwrap(), text.load_image(1).unwrap());
        // Where one folder holds both, the text model is read.
        let mut other = text.model().clone();
        other.points.clear();
        crate::formats::colmap_binary::write_colmap_binary(&root.join("sparse"), &other).unwrap();
        let both = ColmapScene::open(&root, &root.join("images")).unwrap();
        assert_eq!((both.model_format(), both.model()), (Some(ModelFormat::Text), text.model()));
        // A binary camera file's size error names that file.
        let mut small_cam = other.clone();
        small_cam.cameras[0].width -= 1;
        crate::formats::colmap_binary::write_colmap_binary(&bin_root, &small_cam).unwrap();
        let msg = ColmapScene::open(&bin_root, &root.join("images")).unwrap().load_image(0).unwrap_err().to_string();
        assert!(msg.contains("cameras.bin") && msg.contains("47×36"), "{msg}");
    }

    /// The inputs with depth, written from one rendered scene: cameras,
    /// images and depth read back as rendered.
    #[test]
    fn nerfstudio_and_posed_video_scenes_read_back_their_cameras_images_and_depth() {
        for format in [Format::Nerfstudio, Format::PosedVideo] {
            let dir = tempfile::tempdir().unwrap();
            let data = generate(format, &small()).unwrap();
            write(&data, dir.path()).unwrap();
            let synth = &data.scenes[0];
            let scene = ColmapScene::detect(&dir.path().join(&synth.name), None).unwrap();
            let expected = if format == Format::Nerfstudio { SceneInput::Transforms } else { SceneInput::PosedVideo };
            assert_eq!((scene.input(), scene.len(), scene.name()), (expected, 5, synth.name.as_str()), "{format:?}");
            for (i, (v, s)) in scene.views().iter().zip(&synth.views).enumerate() {
                for (a, b) in v.k.iter().flatten().zip(s.camera.k.iter().flatten()) {
                    assert!((a - b).abs() < 1e-9, "{format:?} view {i}: K {:?} vs {:?}", v.k, s.camera.k);
                }
                for (a, b) in v.extrinsic.iter().flatten().zip(s.camera.e.iter().flatten()) {
                    assert!((a - b).abs() < 1e-9, "{format:?} view {i}: E {:?} vs {:?}", v.extrinsic, s.camera.e);
                }
                let depth = scene.load_depth(i).unwrap().unwrap();
                let mut compared = 0;
                for (d, g) in depth.values.iter().zip(&s.depth) {
                    if *g > 0.0 && *g < 65.0 {
                        assert!((d - g).abs() <= 5.1e-4, "{format:?} view {i}: depth {d} vs {g}");
                        compared += 1;
                    }
                }
                assert!(compared > 48 * 36 / 2, "{format:?} view {i}: {compared} pixels");
            }
            let img = scene.load_image(2).unwrap();
            let expected: Vec<f32> = synth.views[2].image.data.iter().map(|&x| f32::from(to_u8(x)) / 255.0).collect();
            assert_eq!(img.data, expected);
            let sample = scene.sample(1, &[0, 3]).unwrap();
            sample.check().unwrap();
            let kind = if format == Format::Nerfstudio { "nerfstudio" } else { "posed-video" };
            assert_eq!(sample.id.to_string(), format!("{kind}/{}/2 [1 4]", synth.name));
            assert!(!scene.select_sources(0, &ViewSelectionOptions::default()).is_empty());
        }
    }

    #[test]
    fn sources_of_another_size_are_cropped_or_padded_when_close_and_resized_otherwise() {
        assert_eq!(SizeFit::between((1000, 659), (1000, 659)), SizeFit::Same);
        assert_eq!(SizeFit::between((1000, 662), (1000, 656)), SizeFit::Window);
        assert_eq!(SizeFit::between((996, 650), (1000, 656)), SizeFit::Window);
        assert_eq!(SizeFit::between((640, 480), (1000, 656)), SizeFit::Resize);
        let k = [[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]];
        let (img, kw) = SizeFit::Window.image(&ramp(40, 30), &k, (42, 29));
        assert_eq!((img.width, img.height, kw), (42, 29, k));
        assert_eq!((img.at(0, 39, 0), img.at(0, 41, 0)), (ramp(40, 30).at(0, 39, 0), ramp(40, 30).at(0, 39, 0)));
        let (img, kr) = SizeFit::Resize.image(&ramp(40, 30), &k, (80, 60));
        assert_eq!((img.width, img.height, kr[0][0], kr[1][2]), (80, 60, 100.0, 30.0));

        // Undistorted images a few pixels apart: each sample has its
        // reference's size, the sources' K unchanged.
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::ColmapUndistorted, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let root = dir.path().join(&data.scenes[0].name);
        let scene = ColmapScene::detect(&root, None).unwrap();
        let sizes: std::collections::BTreeSet<_> = scene.views().iter().map(|v| (v.width, v.height)).collect();
        assert!(sizes.len() > 1, "{sizes:?}");
        assert_eq!(scene.model().cameras.len(), 5);
        for r in 0..scene.len() {
            let others: Vec<usize> = (0..scene.len()).filter(|&s| s != r).collect();
            let sample = scene.sample(r, &others).unwrap();
            sample.check().unwrap();
            assert_eq!((sample.width(), sample.height()), (scene.views()[r].width, scene.views()[r].height));
            for (j, &s) in others.iter().enumerate() {
                assert_ne!(scene.size_fit(s, r), SizeFit::Resize);
                assert_eq!(sample.intrinsics[j + 1], scene.views()[s].k);
            }
        }
        // The rendered depth of each cropped view still reprojects onto the others.
        let b = scene.select_sources(0, &ViewSelectionOptions::default())[0].index;
        let errors = reprojection_errors(&scene, &root, 0, b, 0.0);
        let agree = errors.iter().filter(|e| e.abs() < 0.01).count();
        assert!(agree > errors.len() / 2, "{agree} of {}", errors.len());
    }

    #[test]
    fn detect_tells_the_inputs_apart_and_lists_what_it_looked_for() {
        let dir = tempfile::tempdir().unwrap();
        let msg = ColmapScene::detect(dir.path(), None).unwrap_err().to_string();
        for looked_for in ["transforms.json", "K.txt with poses.txt", "cameras.txt", "images.bin", "sparse/0/"] {
            assert!(msg.contains(looked_for), "{msg}");
        }
        assert!(matches!(ColmapScene::detect(&dir.path().join("none"), None), Err(DataError::MissingFile { .. })));
        std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
        assert!(ColmapScene::detect(&dir.path().join("notes.txt"), None).unwrap_err().to_string().contains("not a transforms.json"));
        // A COLMAP model without an images folder.
        let cam = ColmapCamera { id: 1, model: CameraModel::Pinhole, width: 40, height: 30, params: vec![30.0, 30.0, 20.0, 15.0] };
        one_view_model(&dir.path().join("sparse"), cam, "a.png");
        assert!(ColmapScene::detect(dir.path(), None).unwrap_err().to_string().contains("no images folder"));
        std::fs::create_dir(dir.path().join("images")).unwrap();
        assert_eq!(ColmapScene::detect(dir.path(), None).unwrap().input(), SceneInput::Colmap(ModelFormat::Text));
        // A transforms.json is preferred, and takes no images folder.
        std::fs::write(dir.path().join(TRANSFORMS_JSON), "{ \"frames\": 1 }").unwrap();
        let msg = ColmapScene::detect(dir.path(), None).unwrap_err().to_string();
        assert!(msg.contains("transforms.json") && msg.contains("`frames`: expected an array"), "{msg}");
        let msg = ColmapScene::detect(dir.path(), Some(Path::new("imgs"))).unwrap_err().to_string();
        assert!(msg.contains("only taken with a COLMAP model"), "{msg}");
    }

    #[test]
    fn transforms_paths_without_extension_and_sizes_from_the_image_header() {
        let dir = tempfile::tempdir().unwrap();
        write_png(&dir.path().join("train/r_0.png"), &ramp(40, 30), false).unwrap();
        let gl = "[[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]";
        let json = dir.path().join("transforms_train.json");
        let text = format!("{{ \"camera_angle_x\": 0.9, \"frames\": [ {{ \"file_path\": \"./train/r_0\", \"transform_matrix\": {gl} }} ] }}");
        std::fs::write(&json, &text).unwrap();
        let scene = ColmapScene::detect(&json, None).unwrap();
        let v = &scene.views()[0];
        assert_eq!((v.name.as_str(), v.width, v.height), ("train/r_0.png", 40, 30));
        assert!((v.k[0][0] - 20.0 / 0.45f64.tan()).abs() < 1e-9 && v.k[0][2] == 19.5);
        // The camera sits at z = 2 looking down −z: the world origin is 2 in front.
        assert!((transform_point(&v.extrinsic, [0.0, 0.0, 0.0])[2] - 2.0).abs() < 1e-12);
        assert_eq!(scene.load_image(0).unwrap().width, 40);
        assert!(scene.load_depth(0).unwrap().is_none());
        std::fs::write(&json, text.replace("r_0", "r_1")).unwrap();
        let msg = ColmapScene::detect(&json, None).unwrap_err().to_string();
        assert!(msg.contains("`frames[0].file_path`: no image") && msg.contains("r_1"), "{msg}");
        // A size in the file that is not the image's is named on load.
        std::fs::write(&json, text.replace("\"camera_angle_x\": 0.9", "\"fl_x\": 30, \"w\": 41, \"h\": 30")).unwrap();
        let msg = ColmapScene::detect(&json, None).unwrap().load_image(0).unwrap_err().to_string();
        assert!(msg.contains("r_0.png") && msg.contains("40×30") && msg.contains("`frames[0]` of") && msg.contains("41×30"), "{msg}");
    }

    #[test]
    fn posed_video_frames_and_poses_must_pair_up_and_lost_tracking_is_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(Format::PosedVideo, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let root = dir.path().join(&data.scenes[0].name);
        let poses = std::fs::read_to_string(root.join(POSES_TXT)).unwrap();
        let mut lines: Vec<String> = poses.lines().map(String::from).collect();
        lines[1] = "-inf ".repeat(16);
        std::fs::write(root.join(POSES_TXT), lines.join("\n")).unwrap();
        let scene = ColmapScene::detect(&root, None).unwrap();
        assert_eq!((scene.len(), scene.unposed()), (4, 1));
        assert_eq!(scene.views().iter().map(|v| v.image_id).collect::<Vec<_>>(), vec![1, 3, 4, 5]);
        let dataset = crate::datasets::PosedDataset::from_scene(scene, 2).unwrap();
        assert_eq!(dataset.dropped().count(crate::datasets::DropReason::NonFinitePose), 1);
        std::fs::write(root.join(POSES_TXT), lines[..3].join("\n")).unwrap();
        let msg = ColmapScene::detect(&root, None).unwrap_err().to_string();
        assert!(msg.contains("poses.txt") && msg.contains("3 pose(s) for 5 frame(s)"), "{msg}");
        assert!(msg.contains("000003.png (frame 4) is the first without one"), "names the first frame without a pose: {msg}");
        std::fs::write(root.join(POSES_TXT), format!("{}\n{}\n", poses.trim_end(), lines[0])).unwrap();
        let msg = ColmapScene::detect(&root, None).unwrap_err().to_string();
        assert!(msg.contains("6 pose(s) for 5 frame(s)") && msg.contains("line 6 on has no frame"), "{msg}");
        std::fs::write(root.join(POSES_TXT), poses).unwrap();
        crate::formats::raster::write_png_u16(&root.join("depth/000002.png"), 4, 3, &[1; 12]).unwrap();
        let scene = ColmapScene::detect(&root, None).unwrap();
        assert!(matches!(scene.load_depth(2), Err(DataError::SizeMismatch { depth_size: (4, 3), image_size: (48, 36), .. })));
        std::fs::remove_file(root.join(K_TXT)).unwrap();
        assert!(ColmapScene::detect(&root, None).unwrap_err().to_string().contains("no posed photos found"));
    }

    /// Depth files of a transforms.json in each format read, times
    /// `depth_unit_scale_factor`; a distorted frame's depth undistorted.
    #[test]
    fn transforms_depth_files_in_every_format_read_with_their_unit() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (40, 30);
        let truth: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect();
        let stored: Vec<f32> = truth.iter().map(|d| d * 1000.0).collect();
        for n in 0..5 {
            write_png(&dir.path().join(format!("{n}.png")), &ramp(w, h), false).unwrap();
        }
        let millimetres: Vec<u16> = stored.iter().map(|&d| d as u16).collect();
        crate::formats::raster::write_png_u16(&dir.path().join("d0.png"), w, h, &millimetres).unwrap();
        crate::formats::npy::write_npy_f32(&dir.path().join("d1.npy"), &[h, w], &stored).unwrap();
        crate::formats::exr::write_exr_depth(&dir.path().join("d2.exr"), w, h, &stored).unwrap();
        crate::formats::pfm::write_pfm(&dir.path().join("d3.pfm"), w, h, &stored).unwrap();
        crate::formats::pfm::write_pfm(&dir.path().join("d4.pfm"), w, h, &stored).unwrap();
        let gl = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
        let frame = |n: usize, extra: &str| format!("{{ \"file_path\": \"{n}.png\", \"depth_file_path\": \"d{n}{extra}, \"transform_matrix\": {gl} }}");
        let frames = [frame(0, ".png\""), frame(1, ".npy\""), frame(2, ".exr\""), frame(3, ".pfm\""), frame(4, ".pfm\", \"k1\": -0.1")];
        let json = dir.path().join(TRANSFORMS_JSON);
        std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"frames\": [{}] }}", frames.join(", "))).unwrap();
        let scene = ColmapScene::detect(dir.path(), None).unwrap();
        for i in 0..4 {
            let d = scene.load_depth(i).unwrap().unwrap();
            assert_eq!(d.valid_count(), w * h, "depth file {i}");
            for (a, b) in d.values.iter().zip(&truth) {
                assert!((a - b).abs() < 1e-5, "depth file {i}: {a} vs {b}");
            }
        }
        let distorted = scene.load_depth(4).unwrap().unwrap();
        assert_eq!(scene.colmap_camera(4).model, CameraModel::OpenCv);
        assert_eq!(distorted, undistort_depth(scene.colmap_camera(4), &scene.load_depth(3).unwrap().unwrap()));
        assert_ne!(distorted.values, truth);
        // Other units, and file types that are no depth.
        std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"depth_unit_scale_factor\": 1e-4, \"frames\": [{}] }}", frames[0])).unwrap();
        let d = ColmapScene::detect(dir.path(), None).unwrap().load_depth(0).unwrap().unwrap();
        assert!((d.values[1] - truth[1] / 10.0).abs() < 1e-6, "{} vs {}", d.values[1], truth[1] / 10.0);
        std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"frames\": [{}] }}", frame(0, ".tiff\""))).unwrap();
        let msg = ColmapScene::detect(dir.path(), None).unwrap().load_depth(0).unwrap_err().to_string();
        assert!(msg.contains("d0.tiff") && msg.contains("unknown depth file type `.tiff`"), "{msg}");
    }
}
