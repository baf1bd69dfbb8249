//! nerfstudio / instant-ngp `transforms.json`: posed frames with shared or
//! per-frame intrinsics.
//!
//! ```text
//! {
//!   "camera_model": "OPENCV",                      optional; OPENCV (default), PINHOLE or SIMPLE_PINHOLE
//!   "fl_x": 1100.5, "fl_y": 1101.0,                 focal lengths in pixels (fl_y defaults to fl_x)
//!   "camera_angle_x": 0.69,                         instant-ngp / Blender: horizontal field of view, when fl_x is absent
//!   "cx": 480.0, "cy": 270.0, "w": 960, "h": 540,   principal point (pixel-corner origin, as COLMAP) and size
//!   "k1": 0.01, "k2": 0, "k3": 0, "p1": 0, "p2": 0, radial and tangential distortion (optional)
//!   "frames": [
//!     { "file_path": "images/frame_00001.png",      relative to the json's folder; the extension may be left out
//!       "transform_matrix": [[...4...], ×4],        camera-to-world, OpenGL camera axes (x right, y up, looking down −z)
//!       "depth_file_path": "depth/frame_00001.png", optional
//!       "fl_x": ..., ...                            any intrinsic key, overriding the top level's
//!     }, ...
//!   ]
//! }
//! ```
//!
//! Intrinsics are read per frame with the top level as default. Without
//! `w`/`h` the image header gives the size; without `cx`/`cy` the principal
//! point is the image centre; without `fl_x`, `camera_angle_x` gives it as
//! `w / 2 / tan(camera_angle_x / 2)`. Distortion is nerfstudio's OPENCV
//! (`1 + k1 r² + k2 r⁴ + k3 r⁶` and tangential `p1`, `p2`); `k4` (its r⁸
//! term) is refused when non-zero, as are fisheye and equirectangular
//! cameras. Depth files hold `depth_unit_scale_factor` metres per unit
//! (nerfstudio's default, 1e-3: millimetres in a 16-bit PNG), a top-level
//! key of that name overriding it.
//!
//! The camera-to-world matrices are turned into this crate's world-to-camera
//! extrinsics with OpenCV axes (x right, y down, z forward) by negating the
//! camera's y and z axes: `E = (C · diag(1, −1, −1, 1))⁻¹`.

use std::path::Path;

use serde_json::{Map, Value};

use crate::error::{read_text, DataError, Result};
use crate::formats::colmap::{CameraModel, ColmapCamera};
use crate::formats::raster::MAX_IMAGE_PIXELS;
use crate::geometry::{invert_rigid, Mat4};

/// The file's usual name.
pub const TRANSFORMS_JSON: &str = "transforms.json";

/// nerfstudio's default depth unit: millimetres.
pub const DEFAULT_DEPTH_UNIT_SCALE_FACTOR: f64 = 1e-3;

/// Extensions tried, in order, for a `file_path` written without one.
pub const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"];

/// A frame's intrinsics as the file gives them (the top level's, overridden
/// by the frame's own keys).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Intrinsics {
    /// `fl_x`.
    pub fl_x: Option<f64>,
    /// `fl_y`.
    pub fl_y: Option<f64>,
    /// `cx` (pixel-corner origin).
    pub cx: Option<f64>,
    /// `cy` (pixel-corner origin).
    pub cy: Option<f64>,
    /// `w`.
    pub w: Option<usize>,
    /// `h`.
    pub h: Option<usize>,
    /// `camera_angle_x` (radians).
    pub camera_angle_x: Option<f64>,
    /// `camera_angle_y` (radians).
    pub camera_angle_y: Option<f64>,
    /// `k1`, `k2`, `k3`, `k4`, `p1`, `p2` (0 when absent).
    pub distortion: [f64; 6],
}

/// The distortion keys, in [`Intrinsics::distortion`]'s order.
const DISTORTION_KEYS: [&str; 6] = ["k1", "k2", "k3", "k4", "p1", "p2"];

/// One frame of the file.
#[derive(Clone, Debug, PartialEq)]
pub struct TransformsFrame {
    /// `file_path` as written (relative to the json's folder).
    pub file_path: String,
    /// Its intrinsics.
    pub intrinsics: Intrinsics,
    /// `transform_matrix`: camera-to-world, OpenGL camera axes.
    pub camera_to_world: Mat4,
    /// `depth_file_path`, if any.
    pub depth_file_path: Option<String>,
    /// Its key in the file, `frames[i]`, for messages.
    pub key: String,
}

/// A parsed `transforms.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct Transforms {
    /// The frames, in the file's order.
    pub frames: Vec<TransformsFrame>,
    /// Metres per unit of the depth files.
    pub depth_unit_scale_factor: f64,
    /// nerfstudio's `ply_file_path` (sparse points), if any.
    pub ply_file_path: Option<String>,
}

/// Reads and parses a `transforms.json`.
pub fn read_transforms(path: &Path) -> Result<Transforms> {
    parse_transforms(&read_text(path)?, path)
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// An error about `key` of the file.
fn bad(path: &Path, key: &str, message: impl std::fmt::Display) -> DataError {
    DataError::format(path, format!("`{key}`: {message}"))
}

fn number(path: &Path, key: &str, v: &Value) -> Result<f64> {
    match v.as_f64() {
        Some(x) if x.is_finite() => Ok(x),
        _ => Err(bad(path, key, format!("expected a finite number, found {}", kind(v)))),
    }
}

fn size(path: &Path, key: &str, v: &Value) -> Result<usize> {
    // nerfstudio writes sizes as integers, some exporters as 960.0.
    let x = number(path, key, v)?;
    if !(x >= 1.0 && x.fract() == 0.0 && x <= MAX_IMAGE_PIXELS as f64) {
        return Err(bad(path, key, format!("expected a positive whole number of pixels, found {x}")));
    }
    Ok(x as usize)
}

fn string(path: &Path, key: &str, v: &Value) -> Result<String> {
    match v {
        Value::String(s) => Ok(s.clone()),
        other => Err(bad(path, key, format!("expected a string, found {}", kind(other)))),
    }
}

/// Reads the intrinsic keys of `object` over `base`; `prefix` names the
/// object in messages (`` or `frames[3].`).
fn intrinsics(path: &Path, prefix: &str, object: &Map<String, Value>, base: &Intrinsics) -> Result<Intrinsics> {
    let mut out = base.clone();
    let key = |k: &str| format!("{prefix}{k}");
    let real = |k: &str| object.get(k).map(|v| number(path, &key(k), v)).transpose();
    let positive = |k: &str| -> Result<Option<f64>> {
        match real(k)? {
            Some(x) if x <= 0.0 => Err(bad(path, &key(k), format!("must be positive, found {x}"))),
            other => Ok(other),
        }
    };
    out.fl_x = positive("fl_x")?.or(out.fl_x);
    out.fl_y = positive("fl_y")?.or(out.fl_y);
    out.cx = real("cx")?.or(out.cx);
    out.cy = real("cy")?.or(out.cy);
    for (slot, k) in [(&mut out.camera_angle_x, "camera_angle_x"), (&mut out.camera_angle_y, "camera_angle_y")] {
        if let Some(a) = real(k)? {
            if !(a > 0.0 && a < std::f64::consts::PI) {
                return Err(bad(path, &key(k), format!("expected a field of view in radians in (0, π), found {a}")));
            }
            *slot = Some(a);
        }
    }
    for (slot, k) in [(&mut out.w, "w"), (&mut out.h, "h")] {
        if let Some(v) = object.get(k) {
            *slot = Some(size(path, &key(k), v)?);
        }
    }
    for (i, k) in DISTORTION_KEYS.into_iter().enumerate() {
        if let Some(x) = real(k)? {
            out.distortion[i] = x;
        }
    }
    if let Some(v) = object.get("camera_model") {
        let model = string(path, &key("camera_model"), v)?;
        match model.as_str() {
            "OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE" | "PERSPECTIVE" => {}
            "OPENCV_FISHEYE" | "FISHEYE" | "EQUIRECTANGULAR" | "FISHEYE624" => {
                return Err(bad(path, &key("camera_model"), format!("{model} cameras are not supported (only pinhole cameras with OPENCV distortion)")))
            }
            other => return Err(bad(path, &key("camera_model"), format!("unknown camera model `{other}` (expected OPENCV or PINHOLE)"))),
        }
    }
    if object.get("is_fisheye").is_some_and(|v| v.as_bool() == Some(true)) {
        return Err(bad(path, &key("is_fisheye"), "fisheye cameras are not supported (only pinhole cameras with OPENCV distortion)"));
    }
    if out.distortion[3] != 0.0 {
        return Err(bad(
            path,
            &key("k4"),
            format!("the r⁸ radial term k4 = {} is not supported (only k1, k2, k3, p1, p2): undistort the images first", out.distortion[3]),
        ));
    }
    Ok(out)
}

/// A 4×4 (or 3×4, the last row implied) rigid camera-to-world matrix.
fn transform_matrix(path: &Path, key: &str, v: &Value) -> Result<Mat4> {
    const EXPECTED: &str = "expected a 4×4 camera-to-world matrix (4 rows of 4 numbers)";
    let rows = v.as_array().ok_or_else(|| bad(path, key, format!("{EXPECTED}, found {}", kind(v))))?;
    if rows.len() != 4 && rows.len() != 3 {
        return Err(bad(path, key, format!("{EXPECTED}, found {} rows", rows.len())));
    }
    let mut m = crate::geometry::IDENTITY4;
    for (r, row) in rows.iter().enumerate() {
        let cells = row.as_array().ok_or_else(|| bad(path, &format!("{key}[{r}]"), format!("{EXPECTED}, found {}", kind(row))))?;
        if cells.len() != 4 {
            return Err(bad(path, &format!("{key}[{r}]"), format!("{EXPECTED}, found a row of {}", cells.len())));
        }
        for (c, cell) in cells.iter().enumerate() {
            m[r][c] = number(path, &format!("{key}[{r}][{c}]"), cell)?;
        }
    }
    if [m[3][0], m[3][1], m[3][2], m[3][3] - 1.0].iter().any(|x| x.abs() > 1e-6) {
        return Err(bad(path, key, format!("the last row must be [0, 0, 0, 1], found {:?}", m[3])));
    }
    check_rotation(&m).map_err(|why| bad(path, key, why))?;
    Ok(m)
}

/// Errors unless the top-left 3×3 of `m` is a rotation (within 1e-3).
pub(crate) fn check_rotation(m: &Mat4) -> std::result::Result<(), String> {
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| m[k][i] * m[k][j]).sum();
            worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
        }
    }
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    // Negated so that NaN is refused too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(worst <= 1e-3 && det > 0.0) {
        return Err(format!("the rotation part is not a rotation (|RᵀR − I| = {worst:.2e}, det = {det:.3}): poses must be rigid, without scale"));
    }
    Ok(())
}

/// Parses `transforms.json` text; `path` names the file in errors (a JSON
/// syntax error with its line, any other with the key at fault).
pub fn parse_transforms(text: &str, path: &Path) -> Result<Transforms> {
    // Some Windows tools start the file with a byte-order mark.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let root: Value = serde_json::from_str(text).map_err(|e| DataError::parse(path, e.line().max(1), format!("not valid JSON: {e}")))?;
    let top = root.as_object().ok_or_else(|| DataError::format(path, format!("expected a JSON object with `frames`, found {}", kind(&root))))?;
    let shared = intrinsics(path, "", top, &Intrinsics::default())?;
    let depth_unit_scale_factor = match top.get("depth_unit_scale_factor") {
        Some(v) => match number(path, "depth_unit_scale_factor", v)? {
            s if s > 0.0 => s,
            s => return Err(bad(path, "depth_unit_scale_factor", format!("must be positive, found {s}"))),
        },
        None => DEFAULT_DEPTH_UNIT_SCALE_FACTOR,
    };
    let ply_file_path = top.get("ply_file_path").map(|v| string(path, "ply_file_path", v)).transpose()?;
    let frames = top.get("frames").ok_or_else(|| bad(path, "frames", "missing: expected an array of frames"))?;
    let frames = frames.as_array().ok_or_else(|| bad(path, "frames", format!("expected an array of frames, found {}", kind(frames))))?;
    if frames.is_empty() {
        return Err(bad(path, "frames", "no frame listed"));
    }
    let mut out = Vec::new();
    for (i, frame) in frames.iter().enumerate() {
        let key = format!("frames[{i}]");
        let object = frame.as_object().ok_or_else(|| bad(path, &key, format!("expected an object, found {}", kind(frame))))?;
        let field = |k: &str| object.get(k).ok_or_else(|| bad(path, &format!("{key}.{k}"), "missing"));
        let file_path = string(path, &format!("{key}.file_path"), field("file_path")?)?;
        if file_path.trim().is_empty() {
            return Err(bad(path, &format!("{key}.file_path"), "is empty"));
        }
        let camera_to_world = transform_matrix(path, &format!("{key}.transform_matrix"), field("transform_matrix")?)?;
        let depth_file_path = object.get("depth_file_path").map(|v| string(path, &format!("{key}.depth_file_path"), v)).transpose()?;
        let intrinsics = intrinsics(path, &format!("{key}."), object, &shared)?;
        out.push(TransformsFrame { file_path, intrinsics, camera_to_world, depth_file_path, key });
    }
    Ok(Transforms { frames: out, depth_unit_scale_factor, ply_file_path })
}

/// `C · diag(1, −1, −1, 1)`: a camera-to-world matrix with OpenGL camera
/// axes to OpenCV's, or back (the map is its own inverse).
pub fn flip_camera_axes(c2w: &Mat4) -> Mat4 {
    let mut m = *c2w;
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    m
}

impl TransformsFrame {
    /// World-to-camera extrinsic with OpenCV camera axes.
    pub fn extrinsic(&self) -> Mat4 {
        invert_rigid(&flip_camera_axes(&self.camera_to_world))
    }

    /// Whether the image header must give the size (no `w` or `h`).
    pub fn needs_image_size(&self) -> bool {
        self.intrinsics.w.is_none() || self.intrinsics.h.is_none()
    }

    /// The frame's camera as a COLMAP camera (`id`): PINHOLE, OPENCV, or
    /// FULL_OPENCV when `k3` is set. `image_size` is the image header's
    /// (width, height), used where the file gives no `w`/`h`.
    pub fn camera(&self, id: u32, image_size: Option<(usize, usize)>, path: &Path) -> Result<ColmapCamera> {
        let i = &self.intrinsics;
        let (w, h) = match (i.w, i.h, image_size) {
            (Some(w), Some(h), _) => (w, h),
            (w, h, Some((iw, ih))) => (w.unwrap_or(iw), h.unwrap_or(ih)),
            _ => return Err(bad(path, &self.key, "no image size: expected `w` and `h`")),
        };
        if (w as u64).saturating_mul(h as u64) > MAX_IMAGE_PIXELS {
            return Err(bad(path, &self.key, format!("size {w}×{h} is above the limit of {MAX_IMAGE_PIXELS} pixels")));
        }
        let from_angle = |angle: Option<f64>, side: usize| angle.map(|a| 0.5 * side as f64 / (0.5 * a).tan());
        let fx = i.fl_x.or_else(|| from_angle(i.camera_angle_x, w));
        let fy = i.fl_y.or_else(|| from_angle(i.camera_angle_y, h));
        let (fx, fy) = match (fx, fy) {
            (Some(fx), fy) => (fx, fy.unwrap_or(fx)),
            (None, Some(fy)) => (fy, fy),
            (None, None) => return Err(bad(path, &self.key, "no focal length: expected `fl_x` (or instant-ngp's `camera_angle_x`)")),
        };
        let (cx, cy) = (i.cx.unwrap_or(w as f64 / 2.0), i.cy.unwrap_or(h as f64 / 2.0));
        let [k1, k2, k3, _, p1, p2] = i.distortion;
        let (model, params) = if k3 != 0.0 {
            (CameraModel::FullOpenCv, vec![fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0])
        } else if [k1, k2, p1, p2].iter().any(|&d| d != 0.0) {
            (CameraModel::OpenCv, vec![fx, fy, cx, cy, k1, k2, p1, p2])
        } else {
            (CameraModel::Pinhole, vec![fx, fy, cx, cy])
        };
        Ok(ColmapCamera { id, model, width: w, height: h, params })
    }
}

/// One frame to write: the image and depth paths (relative), the camera and
/// its world-to-camera extrinsic (OpenCV axes).
pub struct FrameToWrite<'a> {
    /// `file_path`.
    pub file_path: &'a str,
    /// `depth_file_path`, if any.
    pub depth_file_path: Option<&'a str>,
    /// A PINHOLE or OPENCV camera.
    pub camera: &'a ColmapCamera,
    /// World-to-camera, OpenCV axes.
    pub extrinsic: Mat4,
}

/// A `transforms.json` as nerfstudio writes it: every frame with its own
/// intrinsics (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, distortion), its
/// camera-to-world matrix in OpenGL axes, and `camera_model` OPENCV.
pub fn format_transforms(frames: &[FrameToWrite]) -> String {
    let frames: Vec<Value> = frames
        .iter()
        .map(|f| {
            let (fx, fy, cx, cy) = f.camera.focal_principal();
            let d = f.camera.distortion();
            let c2w = flip_camera_axes(&invert_rigid(&f.extrinsic));
            let mut frame = serde_json::json!({
                "file_path": f.file_path,
                "transform_matrix": c2w,
                "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": f.camera.width, "h": f.camera.height,
                "k1": d[0], "k2": d[1], "p1": d[2], "p2": d[3],
            });
            if let Some(depth) = f.depth_file_path {
                frame["depth_file_path"] = Value::from(depth);
            }
            frame
        })
        .collect();
    let doc = serde_json::json!({ "camera_model": "OPENCV", "depth_unit_scale_factor": DEFAULT_DEPTH_UNIT_SCALE_FACTOR, "frames": frames });
    serde_json::to_string_pretty(&doc).expect("JSON of numbers and strings")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project, transform_point};

    fn p() -> &'static Path {
        Path::new("/data/transforms.json")
    }

    const GL_IDENTITY: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";

    fn one_frame(top: &str, frame: &str) -> String {
        format!("{{ {top} \"frames\": [ {{ \"file_path\": \"images/a.png\", \"transform_matrix\": {GL_IDENTITY} {frame} }} ] }}")
    }

    fn err(text: &str) -> String {
        parse_transforms(text, p()).unwrap_err().to_string()
    }

    #[test]
    fn opengl_camera_looks_down_minus_z_and_projects_to_the_principal_point() {
        let t = parse_transforms(&one_frame("\"fl_x\": 100, \"fl_y\": 110, \"cx\": 32, \"cy\": 24, \"w\": 64, \"h\": 48,", ""), p()).unwrap();
        let f = &t.frames[0];
        let cam = f.camera(1, None, p()).unwrap();
        assert_eq!((cam.model, cam.width, cam.height), (CameraModel::Pinhole, 64, 48));
        // A point 5 units in front of an OpenGL camera at the origin is at −z.
        let pc = transform_point(&f.extrinsic(), [0.0, 0.0, -5.0]);
        assert!((pc[2] - 5.0).abs() < 1e-12, "{pc:?}");
        // cx = 32 (pixel corners) is the centre 31.5 in this crate's pixels.
        let (u, v) = project(&cam.pinhole_k(), pc).unwrap();
        assert!((u - 31.5).abs() < 1e-12 && (v - 23.5).abs() < 1e-12);
        // OpenGL's y is up: a point above the axis is in the upper rows.
        let (_, v_up) = project(&cam.pinhole_k(), transform_point(&f.extrinsic(), [0.0, 1.0, -5.0])).unwrap();
        assert!(v_up < 23.5);
        assert_eq!(t.depth_unit_scale_factor, 1e-3);
    }

    #[test]
    fn frame_keys_override_the_shared_ones_and_camera_angle_gives_the_focal_length() {
        let text = format!(
            "{{ \"camera_angle_x\": 1.0, \"k1\": 0.1, \"depth_unit_scale_factor\": 0.5, \"frames\": [ \
             {{ \"file_path\": \"./train/r_0\", \"transform_matrix\": {GL_IDENTITY} }}, \
             {{ \"file_path\": \"b.jpg\", \"transform_matrix\": {GL_IDENTITY}, \"fl_x\": 50, \"w\": 80, \"h\": 60, \"k3\": 0.01, \"depth_file_path\": \"d/b.png\" }} ] }}"
        );
        let t = parse_transforms(&text, p()).unwrap();
        assert_eq!(t.depth_unit_scale_factor, 0.5);
        let a = &t.frames[0];
        assert!(a.needs_image_size());
        assert!(a.camera(1, None, p()).unwrap_err().to_string().contains("`frames[0]`: no image size"));
        let cam = a.camera(1, Some((200, 100)), p()).unwrap();
        let f = 100.0 / 0.5f64.tan();
        assert_eq!(cam.model, CameraModel::OpenCv);
        assert_eq!(cam.params, vec![f, f, 100.0, 50.0, 0.1, 0.0, 0.0, 0.0]);
        let b = t.frames[1].camera(2, None, p()).unwrap();
        assert_eq!((b.model, b.width, b.height), (CameraModel::FullOpenCv, 80, 60));
        assert_eq!(b.params, vec![50.0, 50.0, 40.0, 30.0, 0.1, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0]);
        assert_eq!(t.frames[1].depth_file_path.as_deref(), Some("d/b.png"));
    }

    #[test]
    fn errors_name_the_file_and_the_key_or_line() {
        let shared = "\"fl_x\": 100, \"w\": 64, \"h\": 48,";
        let cases = [
            ("{ \"frames\": [ }".to_string(), "transforms.json:1: not valid JSON"),
            ("[1, 2]".to_string(), "expected a JSON object"),
            ("{}".to_string(), "`frames`: missing"),
            ("{ \"frames\": [] }".to_string(), "`frames`: no frame listed"),
            ("{ \"frames\": [ 3 ] }".to_string(), "`frames[0]`: expected an object, found a number"),
            (one_frame("\"fl_x\": \"big\",", ""), "`fl_x`: expected a finite number, found a string"),
            (one_frame("\"fl_x\": -3,", ""), "`fl_x`: must be positive"),
            (one_frame(shared, ", \"w\": 64.5"), "`frames[0].w`: expected a positive whole number"),
            (one_frame(shared, ", \"h\": 1e300"), "`frames[0].h`: expected a positive whole number"),
            (one_frame(shared, ", \"k4\": 0.2"), "`frames[0].k4`: the r⁸ radial term"),
            (one_frame("\"camera_model\": \"OPENCV_FISHEYE\",", ""), "`camera_model`: OPENCV_FISHEYE cameras are not supported"),
            (one_frame("\"is_fisheye\": true,", ""), "`is_fisheye`: fisheye cameras are not supported"),
            (one_frame("\"camera_angle_x\": 4,", ""), "`camera_angle_x`: expected a field of view"),
            (one_frame("\"depth_unit_scale_factor\": 0,", ""), "`depth_unit_scale_factor`: must be positive"),
            ("{ \"frames\": [ { \"file_path\": \"a.png\" } ] }".to_string(), "`frames[0].transform_matrix`: missing"),
            (format!("{{ \"frames\": [ {{ \"transform_matrix\": {GL_IDENTITY} }} ] }}"), "`frames[0].file_path`: missing"),
            ("{ \"frames\": [ { \"file_path\": \"a.png\", \"transform_matrix\": [[1,0,0,0],[0,1,0,0]] } ] }".to_string(), "found 2 rows"),
            ("{ \"frames\": [ { \"file_path\": \"a.png\", \"transform_matrix\": [[1,0,0],[0,1,0,0],[0,0,1,0]] } ] }".to_string(), "[0]`: expected a 4×4"),
            ("{ \"frames\": [ { \"file_path\": \"a.png\", \"transform_matrix\": [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]] } ] }".to_string(), "not a rotation"),
            (
                "{ \"frames\": [ { \"file_path\": \"a.png\", \"transform_matrix\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]] } ] }".to_string(),
                "the last row must be [0, 0, 0, 1]",
            ),
            (
                "{ \"frames\": [ { \"file_path\": \"a.png\", \"transform_matrix\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,null]] } ] }".to_string(),
                "`frames[0].transform_matrix[3][3]`: expected a finite number, found null",
            ),
        ];
        for (text, expected) in cases {
            let msg = err(&text);
            assert!(msg.contains("/data/transforms.json") && msg.contains(expected), "{text}\n→ {msg}\nexpected {expected}");
        }
        let no_focal = parse_transforms(&one_frame("\"w\": 64, \"h\": 48,", ""), p()).unwrap();
        assert!(no_focal.frames[0].camera(1, None, p()).unwrap_err().to_string().contains("`frames[0]`: no focal length"));
    }

    #[test]
    fn written_files_read_back() {
        let cam = ColmapCamera { id: 1, model: CameraModel::OpenCv, width: 64, height: 48, params: vec![50.0, 52.0, 32.5, 24.5, 0.01, -0.02, 0.001, 0.0] };
        let e = crate::camera::look_at([1.0, 2.0, -3.0], [0.0, 0.0, 1.0], 0.2);
        let text = format_transforms(&[FrameToWrite { file_path: "images/0001.png", depth_file_path: Some("depth/0001.png"), camera: &cam, extrinsic: e }]);
        let t = parse_transforms(&text, p()).unwrap();
        let f = &t.frames[0];
        assert_eq!(f.camera(7, None, p()).unwrap(), ColmapCamera { id: 7, ..cam });
        for (a, b) in f.extrinsic().iter().flatten().zip(e.iter().flatten()) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!((f.file_path.as_str(), f.depth_file_path.as_deref()), ("images/0001.png", Some("depth/0001.png")));
    }
}
