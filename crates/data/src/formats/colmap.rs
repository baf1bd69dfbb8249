//! COLMAP sparse models in the *text* format (`colmap model_converter
//! --output_type TXT` writes them from the binary ones):
//!
//! ```text
//! cameras.txt   CAMERA_ID MODEL WIDTH HEIGHT PARAMS...            one line per camera
//! images.txt    IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME      two lines per image,
//!               X Y POINT3D_ID X Y POINT3D_ID ...                 the second may be empty
//! points3D.txt  POINT3D_ID X Y Z R G B ERROR IMAGE_ID POINT2D_IDX ... (optional)
//! ```
//!
//! `#` starts a comment line. The quaternion (Hamilton, w first) and the
//! translation map world to camera, the convention of this crate. NAME is the
//! rest of the line, so names may contain spaces.
//!
//! Only the camera models ramdepth can turn into a pinhole camera are read:
//! SIMPLE_PINHOLE and PINHOLE directly, SIMPLE_RADIAL, RADIAL, OPENCV and
//! FULL_OPENCV (OPENCV with k3 and the rational k4–k6; a nerfstudio
//! `transforms.json` with `k3` becomes one) by resampling the image
//! ([`undistort_image`], depth maps [`undistort_depth`]) to a pinhole camera
//! with the same focal lengths and principal point. Fisheye and the other models are
//! refused with a pointer to `colmap image_undistorter`.
//!
//! The binary format (COLMAP's default) is read and written by
//! [`super::colmap_binary`]; [`read_colmap`] reads whichever a folder holds.
//!
//! COLMAP puts the centre of the top-left pixel at (0.5, 0.5); this crate puts
//! it at (0, 0). [`ColmapCamera`] keeps COLMAP's parameters untouched, and
//! [`ColmapCamera::pinhole_k`] / [`ColmapCamera::from_pinhole_k`] convert.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use crate::error::{read_text, write_bytes, DataError, Result};
use crate::geometry::{Mat3, Mat4, IDENTITY4};
use crate::sample::Image;

/// File name of the camera list.
pub const CAMERAS_TXT: &str = "cameras.txt";
/// File name of the image list.
pub const IMAGES_TXT: &str = "images.txt";
/// File name of the (optional) 3D point list.
pub const POINTS3D_TXT: &str = "points3D.txt";

/// Camera models COLMAP defines that ramdepth does not undistort, with their
/// parameter counts (the names are refused with a clear error rather than
/// reported as unknown).
const UNSUPPORTED_MODELS: &[&str] = &["OPENCV_FISHEYE", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE"];

/// Every `CameraModelId` COLMAP defines: (id, name, number of parameters).
/// The binary format needs the counts to lay out a camera record.
pub const COLMAP_MODEL_IDS: [(i32, &str, usize); 12] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// The COLMAP camera models this crate reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CameraModel {
    /// `f, cx, cy`.
    SimplePinhole,
    /// `fx, fy, cx, cy`.
    Pinhole,
    /// `f, cx, cy, k` (radial r²).
    SimpleRadial,
    /// `f, cx, cy, k1, k2` (radial r², r⁴).
    Radial,
    /// `fx, fy, cx, cy, k1, k2, p1, p2` (radial and tangential).
    OpenCv,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6` (OpenCV's rational model).
    FullOpenCv,
}

impl CameraModel {
    /// Every supported model.
    pub const ALL: [CameraModel; 6] =
        [CameraModel::SimplePinhole, CameraModel::Pinhole, CameraModel::SimpleRadial, CameraModel::Radial, CameraModel::OpenCv, CameraModel::FullOpenCv];

    /// COLMAP's name of the model.
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
            CameraModel::FullOpenCv => "FULL_OPENCV",
        }
    }

    /// The model of a COLMAP name, `None` if unsupported or unknown.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Parameters as COLMAP lists them.
    pub fn param_names(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "f, cx, cy",
            CameraModel::Pinhole => "fx, fy, cx, cy",
            CameraModel::SimpleRadial => "f, cx, cy, k",
            CameraModel::Radial => "f, cx, cy, k1, k2",
            CameraModel::OpenCv => "fx, fy, cx, cy, k1, k2, p1, p2",
            CameraModel::FullOpenCv => "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6",
        }
    }

    /// COLMAP's `CameraModelId` of the model (the binary format's model id).
    pub fn id(self) -> i32 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::OpenCv => 4,
            CameraModel::FullOpenCv => 6,
        }
    }

    /// The model of a `CameraModelId`, `None` if unsupported or unknown.
    pub fn from_id(id: i32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.id() == id)
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole | CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::OpenCv => 8,
            CameraModel::FullOpenCv => 12,
        }
    }
}

/// One line of cameras.txt. `params` are COLMAP's (pixel-corner origin).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    /// CAMERA_ID.
    pub id: u32,
    /// MODEL.
    pub model: CameraModel,
    /// WIDTH in pixels.
    pub width: usize,
    /// HEIGHT in pixels.
    pub height: usize,
    /// PARAMS, as many as [`CameraModel::num_params`].
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// A PINHOLE camera from a K in this crate's convention (pixel centres
    /// at integers; COLMAP's principal point is 0.5 larger). K's skew is
    /// dropped: COLMAP has none.
    pub fn from_pinhole_k(id: u32, width: usize, height: usize, k: &Mat3) -> Self {
        Self { id, model: CameraModel::Pinhole, width, height, params: vec![k[0][0], k[1][1], k[0][2] + 0.5, k[1][2] + 0.5] }
    }

    /// (fx, fy, cx, cy) in COLMAP's convention (pixel-corner origin).
    pub fn focal_principal(&self) -> (f64, f64, f64, f64) {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => (p[0], p[0], p[1], p[2]),
            CameraModel::Pinhole | CameraModel::OpenCv | CameraModel::FullOpenCv => (p[0], p[1], p[2], p[3]),
        }
    }

    /// Distortion as FULL_OPENCV's (k1, k2, p1, p2, k3, k4, k5, k6); zeros
    /// for pinhole models.
    pub fn distortion(&self) -> [f64; 8] {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => [0.0; 8],
            CameraModel::SimpleRadial => [p[3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            CameraModel::Radial => [p[3], p[4], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            CameraModel::OpenCv => [p[4], p[5], p[6], p[7], 0.0, 0.0, 0.0, 0.0],
            CameraModel::FullOpenCv => std::array::from_fn(|i| p[4 + i]),
        }
    }

    /// Whether the image needs resampling to become pinhole.
    pub fn is_distorted(&self) -> bool {
        self.distortion().iter().any(|&d| d != 0.0)
    }

    /// The pinhole K (of the undistorted image) in this crate's convention.
    pub fn pinhole_k(&self) -> Mat3 {
        let (fx, fy, cx, cy) = self.focal_principal();
        [[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]]
    }

    /// Where pixel (u, v) of the pinhole (undistorted) image lies in the
    /// distorted image, both in this crate's pixel convention; COLMAP's
    /// `CamToImg` distortion formulas.
    pub fn distort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let (fx, fy, cx, cy) = self.focal_principal();
        let (cx, cy) = (cx - 0.5, cy - 0.5);
        let (x, y) = distort_normalised(self.distortion(), (u - cx) / fx, (v - cy) / fy);
        (fx * x + cx, fy * y + cy)
    }

    /// Inverse of [`Self::distort_pixel`]: the pinhole pixel of a pixel of
    /// the distorted image (Newton iterations, as COLMAP's
    /// `IterativeUndistortion`).
    pub fn undistort_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        let (fx, fy, cx, cy) = self.focal_principal();
        let (cx, cy) = (cx - 0.5, cy - 0.5);
        let d = self.distortion();
        let target = ((x - cx) / fx, (y - cy) / fy);
        let (mut u, mut v) = target;
        for _ in 0..100 {
            let (fu, fv) = distort_normalised(d, u, v);
            let (ru, rv) = (fu - target.0, fv - target.1);
            if ru.abs() < 1e-15 && rv.abs() < 1e-15 {
                break;
            }
            // Central-difference Jacobian of the distortion map.
            let h = 1e-7;
            let (a1, b1) = distort_normalised(d, u + h, v);
            let (a0, b0) = distort_normalised(d, u - h, v);
            let (c1, d1) = distort_normalised(d, u, v + h);
            let (c0, d0) = distort_normalised(d, u, v - h);
            let (j00, j10, j01, j11) = ((a1 - a0) / (2.0 * h), (b1 - b0) / (2.0 * h), (c1 - c0) / (2.0 * h), (d1 - d0) / (2.0 * h));
            let det = j00 * j11 - j01 * j10;
            if det.abs() < 1e-12 {
                break;
            }
            u -= (j11 * ru - j01 * rv) / det;
            v -= (-j10 * ru + j00 * rv) / det;
        }
        (fx * u + cx, fy * v + cy)
    }
}

/// OPENCV's distortion of a normalised point (COLMAP's formula; the simpler
/// radial models are the special cases with zero coefficients).
fn distort_normalised([k1, k2, p1, p2, k3, k4, k5, k6]: [f64; 8], u: f64, v: f64) -> (f64, f64) {
    let (u2, uv, v2) = (u * u, u * v, v * v);
    let r2 = u2 + v2;
    let (r4, r6) = (r2 * r2, r2 * r2 * r2);
    // COLMAP's FULL_OPENCV: (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶) − 1,
    // which is OPENCV's k1 r² + k2 r⁴ when k3–k6 are 0.
    let radial = if k4 == 0.0 && k5 == 0.0 && k6 == 0.0 {
        k1 * r2 + k2 * r4 + k3 * r6
    } else {
        (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6) - 1.0
    };
    let du = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2);
    let dv = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2);
    (u + du, v + dv)
}

/// Resamples an image of `camera` to the pinhole camera
/// [`ColmapCamera::pinhole_k`] of the same size: bilinear, black where the
/// pinhole pixel maps outside the distorted image. Without distortion the
/// image is returned unchanged. Panics if the image is not the camera's size.
pub fn undistort_image(camera: &ColmapCamera, image: &Image) -> Image {
    assert_eq!((image.width, image.height), (camera.width, camera.height), "image size is not camera {}'s", camera.id);
    if !camera.is_distorted() {
        return image.clone();
    }
    let (w, h) = (image.width, image.height);
    let mut out = Image::zeros(w, h);
    let plane = w * h;
    for r in 0..h {
        for c in 0..w {
            let (x, y) = camera.distort_pixel(c as f64, r as f64);
            // Half a pixel beyond the outer pixel centres is still inside the image.
            if !(x >= -0.5 && y >= -0.5 && x < w as f64 - 0.5 && y < h as f64 - 0.5) {
                continue;
            }
            let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
            for ch in 0..3 {
                let p = &image.data[ch * plane..(ch + 1) * plane];
                let top = p[y0 * w + x0] * (1.0 - ax) + p[y0 * w + x1] * ax;
                let bottom = p[y1 * w + x0] * (1.0 - ax) + p[y1 * w + x1] * ax;
                out.data[ch * plane + r * w + c] = top * (1.0 - ay) + bottom * ay;
            }
        }
    }
    out
}

/// Resamples a depth map of `camera` to its pinhole camera as
/// [`undistort_image`] does the image, but nearest: interpolating across a
/// depth edge would invent depth. Distortion moves pixels, not the camera
/// centre, so the values (depth along the optical axis) are kept. Pinhole
/// pixels mapping outside are invalid.
pub fn undistort_depth(camera: &ColmapCamera, depth: &crate::sample::DepthMap) -> crate::sample::DepthMap {
    assert_eq!((depth.width, depth.height), (camera.width, camera.height), "depth size is not camera {}'s", camera.id);
    if !camera.is_distorted() {
        return depth.clone();
    }
    let (w, h) = (depth.width, depth.height);
    let mut out = crate::sample::DepthMap::empty(w, h);
    for r in 0..h {
        for c in 0..w {
            let (x, y) = camera.distort_pixel(c as f64, r as f64);
            if !(x >= -0.5 && y >= -0.5 && x < w as f64 - 0.5 && y < h as f64 - 0.5) {
                continue;
            }
            let (x, y) = ((x.round() as usize).min(w - 1), (y.round() as usize).min(h - 1));
            out.values[r * w + c] = depth.values[y * w + x];
            out.valid[r * w + c] = depth.valid[y * w + x];
        }
    }
    out
}

/// One 2D observation of an image (second line of its images.txt entry).
#[derive(Clone, Debug, PartialEq)]
pub struct Point2D {
    /// Pixel position, COLMAP's convention.
    pub xy: [f64; 2],
    /// The 3D point it observes; `None` for COLMAP's −1.
    pub point3d_id: Option<u64>,
}

/// One image of images.txt.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    /// IMAGE_ID.
    pub id: u32,
    /// Unit quaternion (w, x, y, z) of the world-to-camera rotation.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
    /// CAMERA_ID of its camera.
    pub camera_id: u32,
    /// NAME: the image path relative to the images folder.
    pub name: String,
    /// Its 2D observations (may be empty).
    pub points2d: Vec<Point2D>,
}

impl ColmapImage {
    /// An image from a world-to-camera extrinsic (the rotation block must
    /// be a rotation); the quaternion is written with w ≥ 0.
    pub fn from_extrinsic(id: u32, camera_id: u32, name: impl Into<String>, e: &Mat4) -> Self {
        let r = Matrix3::from_fn(|i, j| e[i][j]);
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        Self { id, qvec: [s * q.w, s * q.i, s * q.j, s * q.k], tvec: [e[0][3], e[1][3], e[2][3]], camera_id, name: name.into(), points2d: Vec::new() }
    }

    /// World-to-camera rotation of the quaternion.
    pub fn rotation(&self) -> Mat3 {
        quaternion_to_rotation(self.qvec)
    }

    /// World-to-camera 4×4 extrinsic.
    pub fn extrinsic(&self) -> Mat4 {
        let r = self.rotation();
        let mut e = IDENTITY4;
        for i in 0..3 {
            e[i][..3].copy_from_slice(&r[i]);
            e[i][3] = self.tvec[i];
        }
        e
    }

    /// Camera centre in world coordinates, −Rᵀt.
    pub fn centre(&self) -> [f64; 3] {
        let r = self.rotation();
        std::array::from_fn(|i| -(r[0][i] * self.tvec[0] + r[1][i] * self.tvec[1] + r[2][i] * self.tvec[2]))
    }
}

/// Rotation matrix of a unit quaternion (w, x, y, z), Hamilton convention.
pub fn quaternion_to_rotation([w, x, y, z]: [f64; 4]) -> Mat3 {
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// One point of points3D.txt.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    /// POINT3D_ID.
    pub id: u64,
    /// World position.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error (COLMAP writes −1 when unknown).
    pub error: f64,
    /// (IMAGE_ID, POINT2D_IDX) of every observation.
    pub track: Vec<(u32, u32)>,
}

/// A COLMAP sparse model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    /// Cameras, in file order.
    pub cameras: Vec<ColmapCamera>,
    /// Images, in file order.
    pub images: Vec<ColmapImage>,
    /// 3D points, in file order; empty if points3D.txt is absent.
    pub points: Vec<ColmapPoint>,
}

impl ColmapModel {
    /// The camera of an id.
    pub fn camera(&self, id: u32) -> Option<&ColmapCamera> {
        self.cameras.iter().find(|c| c.id == id)
    }

    /// The image of a name.
    pub fn image_by_name(&self, name: &str) -> Option<&ColmapImage> {
        self.images.iter().find(|i| i.name == name)
    }
}

/// The two encodings of a COLMAP model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    /// cameras.txt, images.txt, points3D.txt.
    Text,
    /// cameras.bin, images.bin, points3D.bin (what COLMAP writes by default).
    Binary,
}

impl ModelFormat {
    /// The camera file's name in this format.
    pub fn cameras_file(self) -> &'static str {
        match self {
            ModelFormat::Text => CAMERAS_TXT,
            ModelFormat::Binary => super::colmap_binary::CAMERAS_BIN,
        }
    }

    /// The image file's name in this format.
    pub fn images_file(self) -> &'static str {
        match self {
            ModelFormat::Text => IMAGES_TXT,
            ModelFormat::Binary => super::colmap_binary::IMAGES_BIN,
        }
    }

    /// Whether the folder `dir` itself holds a model in this format (its
    /// camera or its image file).
    pub fn is_in(self, dir: &Path) -> bool {
        dir.join(self.cameras_file()).is_file() || dir.join(self.images_file()).is_file()
    }

    /// Reads the model in this format from `dir` or its `sparse/` or
    /// `sparse/0/` subfolder: [`read_colmap_text`] or
    /// [`super::colmap_binary::read_colmap_binary`].
    pub fn read(self, dir: &Path) -> Result<ColmapModel> {
        match self {
            ModelFormat::Text => read_colmap_text(dir),
            ModelFormat::Binary => super::colmap_binary::read_colmap_binary(dir),
        }
    }
}

/// The folders the model of `dir` is looked for in, in this order: `dir`,
/// `dir/sparse` and `dir/sparse/0` (COLMAP's own layouts).
pub fn model_folders(dir: &Path) -> [PathBuf; 3] {
    [dir.to_path_buf(), dir.join("sparse"), dir.join("sparse").join("0")]
}

/// No model in any of `folders`: `what` names the files looked for.
fn no_model(what: &str, folders: &[PathBuf; 3], hint: &str) -> DataError {
    DataError::Invalid(format!("no COLMAP {what} in {}, {} or {}{hint}", folders[0].display(), folders[1].display(), folders[2].display()))
}

/// The folder holding the model of `dir` in `format`: the first of
/// [`model_folders`] that holds its camera or image file. Where no folder
/// holds a text model but one holds a binary one, the error says how to
/// convert it.
pub fn find_model_in(dir: &Path, format: ModelFormat) -> Result<PathBuf> {
    let folders = model_folders(dir);
    if let Some(found) = folders.iter().find(|c| format.is_in(c)) {
        return Ok(found.clone());
    }
    let binary = folders.iter().find(|c| format == ModelFormat::Text && ModelFormat::Binary.is_in(c));
    let hint = match binary {
        Some(b) => format!(
            "; {} holds a binary model: convert it with `colmap model_converter --input_path {} --output_path {} --output_type TXT`",
            b.display(),
            b.display(),
            b.display()
        ),
        None => String::new(),
    };
    let name = match format {
        ModelFormat::Text => "text",
        ModelFormat::Binary => "binary",
    };
    Err(no_model(&format!("{name} model ({}, {})", format.cameras_file(), format.images_file()), &folders, &hint))
}

/// The folder holding the text model of `dir` ([`find_model_in`] for
/// [`ModelFormat::Text`]).
pub fn find_model_dir(dir: &Path) -> Result<PathBuf> {
    find_model_in(dir, ModelFormat::Text)
}

/// The folder and format of the model of `dir`: the first of
/// [`model_folders`] that holds a text (cameras.txt or images.txt) or
/// binary (cameras.bin or images.bin) model; where one folder holds both,
/// the text one, as `colmap model_converter` leaves the binary original next
/// to the text it wrote (and a text model may have been edited).
pub fn find_model(dir: &Path) -> Result<(PathBuf, ModelFormat)> {
    use super::colmap_binary::{CAMERAS_BIN, IMAGES_BIN};
    let folders = model_folders(dir);
    for c in &folders {
        for format in [ModelFormat::Text, ModelFormat::Binary] {
            if format.is_in(c) {
                return Ok((c.clone(), format));
            }
        }
    }
    Err(no_model(&format!("model ({CAMERAS_TXT} and {IMAGES_TXT}, or {CAMERAS_BIN} and {IMAGES_BIN})"), &folders, ""))
}

/// Reads a model, text or binary, from `dir` or its `sparse/` or
/// `sparse/0/` subfolder ([`find_model`]: text preferred where a folder holds
/// both); the 3D points are optional.
pub fn read_colmap(dir: &Path) -> Result<ColmapModel> {
    let (dir, format) = find_model(dir)?;
    format.read(&dir)
}

/// Reads a text model from `dir` or its `sparse/` or `sparse/0/` subfolder
/// ([`find_model_dir`]); points3D.txt is optional.
pub fn read_colmap_text(dir: &Path) -> Result<ColmapModel> {
    let dir = find_model_dir(dir)?;
    let cameras = read_cameras_txt(&dir.join(CAMERAS_TXT))?;
    let images = read_images_txt(&dir.join(IMAGES_TXT), &cameras)?;
    let points_path = dir.join(POINTS3D_TXT);
    let points = if points_path.is_file() { read_points3d_txt(&points_path)? } else { Vec::new() };
    Ok(ColmapModel { cameras, images, points })
}

/// Reads cameras.txt.
pub fn read_cameras_txt(path: &Path) -> Result<Vec<ColmapCamera>> {
    parse_cameras_txt(&read_text(path)?, path)
}

/// Reads images.txt; every CAMERA_ID must be one of `cameras`.
pub fn read_images_txt(path: &Path, cameras: &[ColmapCamera]) -> Result<Vec<ColmapImage>> {
    parse_images_txt(&read_text(path)?, path, cameras)
}

/// Reads points3D.txt.
pub fn read_points3d_txt(path: &Path) -> Result<Vec<ColmapPoint>> {
    parse_points3d_txt(&read_text(path)?, path)
}

fn is_skipped(line: &str) -> bool {
    let t = line.trim();
    t.is_empty() || t.starts_with('#')
}

fn uint<T: std::str::FromStr>(path: &Path, line: usize, token: &str, what: &str) -> Result<T> {
    token.parse().map_err(|_| DataError::parse(path, line, format!("{what} `{token}` is not a non-negative integer")))
}

fn real(path: &Path, line: usize, token: &str, what: &str) -> Result<f64> {
    match token.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(DataError::parse(path, line, format!("{what} `{token}` is not a finite number"))),
    }
}

/// Parses cameras.txt text; `path` names the file in errors.
pub fn parse_cameras_txt(text: &str, path: &Path) -> Result<Vec<ColmapCamera>> {
    let mut cameras = Vec::new();
    let mut lines_of: HashMap<u32, usize> = HashMap::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if is_skipped(raw) {
            continue;
        }
        let f: Vec<&str> = raw.split_whitespace().collect();
        if f.len() < 4 {
            return Err(DataError::parse(path, line, format!("expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, found {} field(s)", f.len())));
        }
        let id: u32 = uint(path, line, f[0], "CAMERA_ID")?;
        let model = match CameraModel::from_name(f[1]) {
            Some(m) => m,
            None if UNSUPPORTED_MODELS.contains(&f[1]) => return Err(DataError::parse(path, line, unsupported_model(id, f[1]))),
            None => {
                return Err(DataError::parse(
                    path,
                    line,
                    format!("camera {id}: unknown camera model `{}` (expected e.g. PINHOLE, SIMPLE_RADIAL or OPENCV)", f[1]),
                ))
            }
        };
        let width: usize = uint(path, line, f[2], "WIDTH")?;
        let height: usize = uint(path, line, f[3], "HEIGHT")?;
        if width == 0 || height == 0 {
            return Err(DataError::parse(path, line, empty_camera(id, width as u64, height as u64)));
        }
        let params = f[4..].iter().enumerate().map(|(k, t)| real(path, line, t, &format!("parameter {}", k + 1))).collect::<Result<Vec<f64>>>()?;
        if params.len() != model.num_params() {
            return Err(DataError::parse(
                path,
                line,
                format!("camera {id}: {} takes {} parameters ({}), found {}", model.name(), model.num_params(), model.param_names(), params.len()),
            ));
        }
        let camera = ColmapCamera { id, model, width, height, params };
        check_focal(&camera).map_err(|m| DataError::parse(path, line, m))?;
        if let Some(first) = lines_of.insert(id, line) {
            return Err(DataError::parse(path, line, format!("duplicate CAMERA_ID {id} (first defined on line {first})")));
        }
        cameras.push(camera);
    }
    Ok(cameras)
}

/// The refusal of a camera model COLMAP defines but ramdepth does not undistort.
pub(crate) fn unsupported_model(id: u32, name: &str) -> String {
    format!(
        "camera {id}: camera model {name} is not supported (only SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV); \
         undistort the images first with `colmap image_undistorter`, which writes PINHOLE cameras"
    )
}

pub(crate) fn empty_camera(id: u32, width: u64, height: u64) -> String {
    format!("camera {id}: size {width}×{height} is empty")
}

/// Errors unless both focal lengths are positive (a zero or negative focal
/// length projects nothing).
pub(crate) fn check_focal(camera: &ColmapCamera) -> std::result::Result<(), String> {
    let (fx, fy, _, _) = camera.focal_principal();
    if fx <= 0.0 || fy <= 0.0 {
        return Err(format!("camera {}: focal length must be positive, found {fx}, {fy}", camera.id));
    }
    Ok(())
}

/// The quaternion normalised, or why it is not a rotation: non-finite, of
/// norm 0, or too far from unit norm to be one written by COLMAP.
pub(crate) fn unit_quaternion(id: u32, qvec: [f64; 4]) -> std::result::Result<[f64; 4], String> {
    if !qvec.iter().all(|v| v.is_finite()) {
        return Err(format!("image {id}: quaternion (QW QX QY QZ) {qvec:?} is not finite"));
    }
    let norm = qvec.iter().map(|v| v * v).sum::<f64>().sqrt();
    // Negated so that a NaN norm is refused too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !((norm - 1.0).abs() <= 1e-3) {
        return Err(format!("image {id}: quaternion (QW QX QY QZ) has norm {norm}, expected a unit quaternion"));
    }
    Ok(qvec.map(|v| v / norm))
}

/// The first `n` whitespace-separated tokens of a line and the rest, trimmed.
fn split_tokens(line: &str, n: usize) -> (Vec<&str>, &str) {
    let mut rest = line;
    let mut tokens = Vec::with_capacity(n);
    for _ in 0..n {
        rest = rest.trim_start();
        if rest.is_empty() {
            break;
        }
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        tokens.push(&rest[..end]);
        rest = &rest[end..];
    }
    (tokens, rest.trim())
}

/// Parses images.txt text; `path` names the file in errors.
pub fn parse_images_txt(text: &str, path: &Path, cameras: &[ColmapCamera]) -> Result<Vec<ColmapImage>> {
    const LAYOUT: &str = "`IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`";
    let lines: Vec<&str> = text.lines().collect();
    let mut images = Vec::new();
    let mut ids: HashMap<u32, usize> = HashMap::new();
    let mut names: HashMap<String, usize> = HashMap::new();
    let mut i = 0;
    while i < lines.len() {
        let line = i + 1;
        if is_skipped(lines[i]) {
            i += 1;
            continue;
        }
        let (f, name) = split_tokens(lines[i], 9);
        if f.len() < 9 || name.is_empty() {
            let found = lines[i].split_whitespace().count();
            return Err(DataError::parse(path, line, format!("expected {LAYOUT} (10 fields), found {found} field(s)")));
        }
        let id: u32 = uint(path, line, f[0], "IMAGE_ID")?;
        let q = ["QW", "QX", "QY", "QZ"];
        let mut qvec = [0.0; 4];
        for k in 0..4 {
            qvec[k] = real(path, line, f[1 + k], q[k])?;
        }
        let t = ["TX", "TY", "TZ"];
        let mut tvec = [0.0; 3];
        for k in 0..3 {
            tvec[k] = real(path, line, f[5 + k], t[k])?;
        }
        let qvec = unit_quaternion(id, qvec).map_err(|m| DataError::parse(path, line, m))?;
        let camera_id: u32 = uint(path, line, f[8], "CAMERA_ID")?;
        if !cameras.iter().any(|c| c.id == camera_id) {
            return Err(DataError::parse(path, line, format!("image {id} refers to camera {camera_id}, which {CAMERAS_TXT} does not define")));
        }
        if let Some(first) = ids.insert(id, line) {
            return Err(DataError::parse(path, line, format!("duplicate IMAGE_ID {id} (first defined on line {first})")));
        }
        if let Some(first) = names.insert(name.to_string(), line) {
            return Err(DataError::parse(path, line, format!("duplicate image NAME `{name}` (first listed on line {first})")));
        }
        // The POINTS2D line follows, possibly empty (or missing at the end of the file).
        i += 1;
        let mut points2d = Vec::new();
        if i < lines.len() {
            let pline = i + 1;
            let p: Vec<&str> = lines[i].split_whitespace().collect();
            if !p.len().is_multiple_of(3) {
                return Err(DataError::parse(
                    path,
                    pline,
                    format!(
                        "image {id}: expected the POINTS2D line `X Y POINT3D_ID ...` (a multiple of 3 fields, possibly none), found {} field(s); \
                         images.txt holds two lines per image",
                        p.len()
                    ),
                ));
            }
            for c in p.chunks_exact(3) {
                let x = real(path, pline, c[0], "POINTS2D X")?;
                let y = real(path, pline, c[1], "POINTS2D Y")?;
                let pid = if c[2] == "-1" { None } else { Some(uint::<u64>(path, pline, c[2], "POINT3D_ID")?) };
                points2d.push(Point2D { xy: [x, y], point3d_id: pid });
            }
            i += 1;
        }
        images.push(ColmapImage { id, qvec, tvec, camera_id, name: name.to_string(), points2d });
    }
    Ok(images)
}

/// Parses points3D.txt text; `path` names the file in errors.
pub fn parse_points3d_txt(text: &str, path: &Path) -> Result<Vec<ColmapPoint>> {
    let mut points = Vec::new();
    let mut ids: HashMap<u64, usize> = HashMap::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if is_skipped(raw) {
            continue;
        }
        let f: Vec<&str> = raw.split_whitespace().collect();
        if f.len() < 8 || !(f.len() - 8).is_multiple_of(2) {
            return Err(DataError::parse(path, line, format!("expected `POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`, found {} field(s)", f.len())));
        }
        let id: u64 = uint(path, line, f[0], "POINT3D_ID")?;
        let xyz = [real(path, line, f[1], "X")?, real(path, line, f[2], "Y")?, real(path, line, f[3], "Z")?];
        let rgb = [uint::<u8>(path, line, f[4], "R")?, uint::<u8>(path, line, f[5], "G")?, uint::<u8>(path, line, f[6], "B")?];
        let error = real(path, line, f[7], "ERROR")?;
        let track = f[8..]
            .chunks_exact(2)
            .map(|c| Ok((uint(path, line, c[0], "IMAGE_ID")?, uint(path, line, c[1], "POINT2D_IDX")?)))
            .collect::<Result<Vec<(u32, u32)>>>()?;
        if let Some(first) = ids.insert(id, line) {
            return Err(DataError::parse(path, line, format!("duplicate POINT3D_ID {id} (first defined on line {first})")));
        }
        points.push(ColmapPoint { id, xyz, rgb, error, track });
    }
    Ok(points)
}

/// cameras.txt text of a model.
pub fn format_cameras_txt(cameras: &[ColmapCamera]) -> String {
    let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    let _ = writeln!(s, "# Number of cameras: {}", cameras.len());
    for c in cameras {
        let _ = write!(s, "{} {} {} {}", c.id, c.model.name(), c.width, c.height);
        for p in &c.params {
            // `{}` of f64 is the shortest text that reads back to the same value.
            let _ = write!(s, " {p}");
        }
        s.push('\n');
    }
    s
}

/// images.txt text of a model.
pub fn format_images_txt(images: &[ColmapImage]) -> String {
    let observations: usize = images.iter().map(|i| i.points2d.len()).sum();
    let mean = if images.is_empty() { 0.0 } else { observations as f64 / images.len() as f64 };
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(s, "# Number of images: {}, mean observations per image: {mean}", images.len());
    for im in images {
        let [qw, qx, qy, qz] = im.qvec;
        let [tx, ty, tz] = im.tvec;
        let _ = writeln!(s, "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}", im.id, im.camera_id, im.name);
        let obs: Vec<String> =
            im.points2d.iter().map(|p| format!("{} {} {}", p.xy[0], p.xy[1], p.point3d_id.map_or("-1".to_string(), |id| id.to_string()))).collect();
        s.push_str(&obs.join(" "));
        s.push('\n');
    }
    s
}

/// points3D.txt text of a model.
pub fn format_points3d_txt(points: &[ColmapPoint]) -> String {
    let track: usize = points.iter().map(|p| p.track.len()).sum();
    let mean = if points.is_empty() { 0.0 } else { track as f64 / points.len() as f64 };
    let mut s = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    let _ = writeln!(s, "# Number of points: {}, mean track length: {mean}", points.len());
    for p in points {
        let [x, y, z] = p.xyz;
        let [r, g, b] = p.rgb;
        let _ = write!(s, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error);
        for (im, idx) in &p.track {
            let _ = write!(s, " {im} {idx}");
        }
        s.push('\n');
    }
    s
}

/// Writes cameras.txt, images.txt and points3D.txt (possibly with no
/// point) into `dir`, creating it.
pub fn write_colmap_text(dir: &Path, model: &ColmapModel) -> Result<()> {
    write_bytes(&dir.join(CAMERAS_TXT), format_cameras_txt(&model.cameras).as_bytes())?;
    write_bytes(&dir.join(IMAGES_TXT), format_images_txt(&model.images).as_bytes())?;
    write_bytes(&dir.join(POINTS3D_TXT), format_points3d_txt(&model.points).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(model: CameraModel, params: Vec<f64>) -> ColmapCamera {
        ColmapCamera { id: 1, model, width: 64, height: 48, params }
    }

    const CAMERAS: &str = "# Camera list\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE 64 48 50 52 32 24\n2 SIMPLE_RADIAL 64 48 55 32 24 0.01\n";

    fn images_txt() -> String {
        "# Image list\n\
         1 1 0 0 0 0.5 0 0 1 a.png\n\
         10.5 3.25 -1 11 12 7\n\
         2 0.7071067811865476 0 0.7071067811865476 0 1 2 3 2 sub dir/b c.png\n\
         \n"
        .to_string()
    }

    fn parse_err(text: &str, file: &str) -> (usize, String) {
        let cams = parse_cameras_txt(CAMERAS, Path::new("/m/cameras.txt")).unwrap();
        let r = if file == "cameras" {
            parse_cameras_txt(text, Path::new("/m/cameras.txt")).map(|_| ())
        } else if file == "images" {
            parse_images_txt(text, Path::new("/m/images.txt"), &cams).map(|_| ())
        } else {
            parse_points3d_txt(text, Path::new("/m/points3D.txt")).map(|_| ())
        };
        match r.unwrap_err() {
            e @ DataError::Parse { line, .. } => {
                let msg = e.to_string();
                let name = if file == "points" { "points3D.txt".to_string() } else { format!("{file}.txt") };
                assert!(msg.starts_with(&format!("/m/{name}:{line}: ")), "{msg}");
                (line, msg)
            }
            other => panic!("expected a parse error, got {other}"),
        }
    }

    #[test]
    fn colmap_cameras_and_images_parse_with_names_with_spaces_and_empty_points_lines() {
        let cams = parse_cameras_txt(CAMERAS, Path::new("c")).unwrap();
        assert_eq!(cams.len(), 2);
        assert_eq!(cams[1].model, CameraModel::SimpleRadial);
        assert_eq!(cams[1].focal_principal(), (55.0, 55.0, 32.0, 24.0));
        let ims = parse_images_txt(&images_txt(), Path::new("i"), &cams).unwrap();
        assert_eq!(ims.len(), 2);
        assert_eq!(ims[0].points2d, vec![Point2D { xy: [10.5, 3.25], point3d_id: None }, Point2D { xy: [11.0, 12.0], point3d_id: Some(7) }]);
        assert_eq!(ims[1].name, "sub dir/b c.png");
        assert!(ims[1].points2d.is_empty());
        // 90° about y: camera x axis is world −z.
        let e = ims[1].extrinsic();
        assert!((e[0][2] - 1.0).abs() < 1e-12 && (e[2][0] + 1.0).abs() < 1e-12 && e[0][3] == 1.0);
    }

    #[test]
    fn colmap_malformed_lines_name_file_and_line() {
        let (line, msg) = parse_err("# c\n1 PINHOLE 64 48 50 52 32\n", "cameras");
        assert_eq!(line, 2);
        assert!(msg.contains("PINHOLE takes 4 parameters") && msg.contains("found 3"), "{msg}");
        let (line, msg) = parse_err("1 PINHOLE 64\n", "cameras");
        assert!(line == 1 && msg.contains("found 3 field(s)"), "{msg}");
        let (line, msg) = parse_err("\n\n1 PINHOLE 64 4x8 50 52 32 24\n", "cameras");
        assert!(line == 3 && msg.contains("HEIGHT `4x8`"), "{msg}");
        let (line, msg) = parse_err("1 PINHOLE 64 48 50 nan 32 24\n", "cameras");
        assert!(line == 1 && msg.contains("parameter 2 `nan`"), "{msg}");
        let (line, msg) = parse_err("1 PINHOLE 64 48 50 52 32 24\n#\n1 PINHOLE 64 48 50 52 32 24\n", "cameras");
        assert!(line == 3 && msg.contains("duplicate CAMERA_ID 1") && msg.contains("line 1"), "{msg}");
        let (line, msg) = parse_err("1 WEIRD 64 48 1 2 3\n", "cameras");
        assert!(line == 1 && msg.contains("unknown camera model `WEIRD`"), "{msg}");

        let (line, msg) = parse_err("# x\n1 1 0 0 0 0 0 0 9 a.png\n\n", "images");
        assert!(line == 2 && msg.contains("camera 9") && msg.contains("does not define"), "{msg}");
        let (line, msg) = parse_err("1 1 0 0 0 0 0 0 1\n\n", "images");
        assert!(line == 1 && msg.contains("found 9 field(s)"), "{msg}");
        let (line, msg) = parse_err("1 0 0 0 0 0 0 0 1 a.png\n\n", "images");
        assert!(line == 1 && msg.contains("norm 0"), "{msg}");
        let (line, msg) = parse_err("1 1 0.2 0 0 0 0 0 1 a.png\n\n", "images");
        assert!(line == 1 && msg.contains("unit quaternion"), "{msg}");
        let (line, msg) = parse_err("1 1 0 0 0 0 0 zero 1 a.png\n\n", "images");
        assert!(line == 1 && msg.contains("TZ `zero`"), "{msg}");
        let (line, msg) = parse_err("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 0 1 b.png\n1 2\n", "images");
        assert!(line == 4 && msg.contains("POINTS2D") && msg.contains("found 2"), "{msg}");
        // One line per image (no POINTS2D lines): the second header is read as points.
        let (line, _) = parse_err("1 1 0 0 0 0 0 0 1 a.png\n2 1 0 0 0 0 0 0 1 b.png\n", "images");
        assert_eq!(line, 2);
        let (line, msg) = parse_err("1 1 0 0 0 0 0 0 1 a.png\n\n#\n1 1 0 0 0 0 0 0 1 b.png\n\n", "images");
        assert!(line == 4 && msg.contains("duplicate IMAGE_ID 1") && msg.contains("line 1"), "{msg}");
        let (line, msg) = parse_err("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 0 1 a.png\n\n", "images");
        assert!(line == 3 && msg.contains("duplicate image NAME `a.png`"), "{msg}");

        let (line, msg) = parse_err("# p\n1 0 0 1 255 0 0 0.5 1\n", "points");
        assert!(line == 2 && msg.contains("found 9 field(s)"), "{msg}");
        let (line, msg) = parse_err("1 0 0 1 256 0 0 0.5\n", "points");
        assert!(line == 1 && msg.contains("R `256`"), "{msg}");
        let (line, msg) = parse_err("1 0 0 1 1 0 0 0.5\n1 0 0 1 1 0 0 0.5 3 4\n", "points");
        assert!(line == 2 && msg.contains("duplicate POINT3D_ID 1"), "{msg}");
    }

    #[test]
    fn colmap_fisheye_models_are_refused_with_the_undistorter_hint() {
        for model in UNSUPPORTED_MODELS {
            let text = format!("# c\n\n3 {model} 640 480 300 320 240 0.1 0.2 0.3 0.4 0.5\n");
            let (line, msg) = parse_err(&text, "cameras");
            assert_eq!(line, 3);
            assert!(msg.contains(model) && msg.contains("colmap image_undistorter") && msg.contains("/m/cameras.txt:3"), "{msg}");
        }
    }

    #[test]
    fn colmap_text_model_round_trips_and_sparse_layouts_are_found() {
        let cams = parse_cameras_txt(CAMERAS, Path::new("c")).unwrap();
        let images = parse_images_txt(&images_txt(), Path::new("i"), &cams).unwrap();
        let points = vec![
            ColmapPoint { id: 7, xyz: [0.1, -2.0, 3.0e5], rgb: [1, 2, 255], error: 0.25, track: vec![(1, 1), (2, 0)] },
            ColmapPoint { id: 9, xyz: [1.0 / 3.0, 0.0, 1.0], rgb: [0, 0, 0], error: -1.0, track: vec![] },
        ];
        let model = ColmapModel { cameras: cams, images, points };
        for layout in ["", "sparse", "sparse/0"] {
            let root = tempfile::tempdir().unwrap();
            let dir = root.path().join(layout);
            write_colmap_text(&dir, &model).unwrap();
            assert_eq!(find_model_dir(root.path()).unwrap(), dir);
            assert_eq!(read_colmap_text(root.path()).unwrap(), model, "layout `{layout}`");
        }
        // points3D.txt is optional.
        let root = tempfile::tempdir().unwrap();
        write_colmap_text(root.path(), &model).unwrap();
        std::fs::remove_file(root.path().join(POINTS3D_TXT)).unwrap();
        let back = read_colmap_text(root.path()).unwrap();
        assert!(back.points.is_empty() && back.images.len() == 2);
        // Missing images.txt names the file.
        std::fs::remove_file(root.path().join(IMAGES_TXT)).unwrap();
        assert!(matches!(read_colmap_text(root.path()), Err(DataError::MissingFile { path }) if path.ends_with(IMAGES_TXT)));
    }

    #[test]
    fn colmap_no_model_and_binary_model_errors_say_where_they_looked() {
        let root = tempfile::tempdir().unwrap();
        let msg = read_colmap_text(root.path()).unwrap_err().to_string();
        assert!(msg.contains("sparse") && msg.contains("cameras.txt"), "{msg}");
        std::fs::create_dir_all(root.path().join("sparse/0")).unwrap();
        std::fs::write(root.path().join("sparse/0/cameras.bin"), b"").unwrap();
        let msg = read_colmap_text(root.path()).unwrap_err().to_string();
        assert!(msg.contains("model_converter") && msg.contains("--output_type TXT"), "{msg}");
    }

    #[test]
    fn colmap_quaternions_round_trip_through_extrinsics() {
        let q = {
            let v = [0.3f64, -0.5, 0.7, 0.2];
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            v.map(|x| x / n)
        };
        let im = ColmapImage { id: 1, qvec: q, tvec: [1.0, -2.0, 0.5], camera_id: 1, name: "x".into(), points2d: vec![] };
        let e = im.extrinsic();
        let back = ColmapImage::from_extrinsic(1, 1, "x", &e);
        for k in 0..4 {
            assert!((back.qvec[k] - q[k]).abs() < 1e-12, "{:?} {:?}", back.qvec, q);
        }
        // The centre maps to the camera origin.
        let c = im.centre();
        let p = crate::geometry::transform_point(&e, c);
        assert!(p.iter().all(|v| v.abs() < 1e-12));
        // The rotation is orthonormal.
        let r = im.rotation();
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn colmap_pinhole_k_shifts_the_principal_point_by_half_a_pixel() {
        let c = cam(CameraModel::SimplePinhole, vec![100.0, 32.0, 24.0]);
        assert_eq!(c.pinhole_k(), [[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]]);
        let k = [[80.0, 0.0, 30.25], [0.0, 81.0, 20.0], [0.0, 0.0, 1.0]];
        assert_eq!(ColmapCamera::from_pinhole_k(4, 64, 48, &k).pinhole_k(), k);
        assert!(!c.is_distorted());
        assert!(!cam(CameraModel::OpenCv, vec![50.0, 50.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0]).is_distorted());
    }

    #[test]
    fn colmap_distortion_matches_the_formula_and_undistorts_back() {
        let c = cam(CameraModel::OpenCv, vec![50.0, 55.0, 32.0, 24.0, -0.2, 0.05, 0.003, -0.002]);
        // By hand: pinhole pixel (50, 10) in crate convention.
        let (u, v) = ((50.0 - 31.5) / 50.0, (10.0 - 23.5) / 55.0);
        let r2: f64 = u * u + v * v;
        let radial = -0.2 * r2 + 0.05 * r2 * r2;
        let du = u * radial + 2.0 * 0.003 * u * v + -0.002 * (r2 + 2.0 * u * u);
        let dv = v * radial + 2.0 * -0.002 * u * v + 0.003 * (r2 + 2.0 * v * v);
        let expected = (50.0 * (u + du) + 31.5, 55.0 * (v + dv) + 23.5);
        let (x, y) = c.distort_pixel(50.0, 10.0);
        assert!((x - expected.0).abs() < 1e-12 && (y - expected.1).abs() < 1e-12);
        assert!((x - 50.0).abs() > 0.5, "the test point must move");
        for model in [CameraModel::SimpleRadial, CameraModel::Radial, CameraModel::OpenCv] {
            let params = match model {
                CameraModel::SimpleRadial => vec![50.0, 32.0, 24.0, -0.15],
                CameraModel::Radial => vec![50.0, 32.0, 24.0, -0.15, 0.04],
                _ => c.params.clone(),
            };
            let c = cam(model, params);
            for (pu, pv) in [(50.0, 10.0), (3.0, 44.0), (31.5, 23.5), (60.0, 40.0)] {
                let (x, y) = c.distort_pixel(pu, pv);
                let (bu, bv) = c.undistort_pixel(x, y);
                assert!((bu - pu).abs() < 1e-3 && (bv - pv).abs() < 1e-3, "{model:?}: ({pu},{pv}) → ({x},{y}) → ({bu},{bv})");
            }
        }
    }

    #[test]
    fn colmap_undistorted_image_puts_a_distorted_point_at_its_pinhole_position() {
        let c = cam(CameraModel::Radial, vec![50.0, 32.0, 24.0, -0.2, 0.03]);
        // A distorted image whose channels encode the distorted pixel position
        // (bilinear sampling of a linear ramp is exact).
        let (w, h) = (64, 48);
        let mut img = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                *img.at_mut(0, x, y) = x as f32 / 64.0;
                *img.at_mut(1, x, y) = y as f32 / 64.0;
                *img.at_mut(2, x, y) = 1.0;
            }
        }
        let out = undistort_image(&c, &img);
        // A scene point's distorted pixel and its pinhole pixel.
        let pinhole = (55.0, 8.0);
        let distorted = c.distort_pixel(pinhole.0, pinhole.1);
        let (x, y) = (f64::from(out.at(0, 55, 8)) * 64.0, f64::from(out.at(1, 55, 8)) * 64.0);
        assert!((x - distorted.0).abs() < 1e-3 && (y - distorted.1).abs() < 1e-3, "({x},{y}) vs {distorted:?}");
        // And back: the pinhole position of that distorted point is the pixel.
        let (bu, bv) = c.undistort_pixel(distorted.0, distorted.1);
        assert!((bu - pinhole.0).abs() < 1e-3 && (bv - pinhole.1).abs() < 1e-3);
        // Barrel distortion pulls the corners inwards, so the whole image stays covered.
        assert!(out.data[2 * w * h..].iter().all(|&b| b == 1.0));
        // Pincushion pushes the corners out of the image: they turn black.
        let pin = cam(CameraModel::SimpleRadial, vec![50.0, 32.0, 24.0, 0.3]);
        let out = undistort_image(&pin, &img);
        assert_eq!(out.at(2, 0, 0), 0.0);
        assert_eq!(out.at(2, 32, 24), 1.0);
        // No distortion: untouched.
        let plain = cam(CameraModel::SimpleRadial, vec![50.0, 32.0, 24.0, 0.0]);
        assert_eq!(undistort_image(&plain, &img), img);
    }
}
