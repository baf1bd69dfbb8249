//! A user's posed photos as a pinhole scene: a COLMAP model (text or binary)
//! plus its images folder, a nerfstudio / instant-ngp `transforms.json`, or
//! a posed video folder (`K.txt`, `poses.txt`, frames); per-view pinhole
//! cameras, undistorted images, optional ground-truth depth, source
//! selection, and [`MultiViewSample`]s for the existing transforms and
//! batcher (what `ramdepth predict` reads). Every input is held as a COLMAP
//! model, so the undistortion and the view selection are COLMAP's for all.

use std::path::{Path, PathBuf};

use crate::camera::Camera;
use crate::datasets::check_depth_size;
use crate::error::{read_text, DataError, Result};
use crate::formats::colmap::{
    find_model, undistort_depth, undistort_image, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, ModelFormat, CAMERAS_TXT, IMAGES_TXT,
};
use crate::formats::colmap_binary::{CAMERAS_BIN, IMAGES_BIN};
use crate::formats::posed_video::{parse_k_txt, parse_poses_txt, DEPTH_UNIT, K_TXT, POSES_TXT};
use crate::formats::raster::{image_dimensions, read_image_checked};
use crate::formats::transforms_json::{read_transforms, IMAGE_EXTENSIONS, TRANSFORMS_JSON};
use crate::geometry::{invert_rigid, scale_intrinsics, Mat3, Mat4};
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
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
        let model = format.read(&dir)?;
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

    /// The best `count` sources of view `reference` by pose overlap, with
    /// the default options ([`Self::select_sources`]): what the posed
    /// loader, `predict` and `rank` take as a reference's candidates.
    pub fn best_sources(&self, reference: usize, count: usize) -> Vec<SourceCandidate> {
        self.select_sources(reference, &ViewSelectionOptions::default()).into_iter().filter(|c| c.score > 0.0).take(count).collect()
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
