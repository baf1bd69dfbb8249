//! COLMAP sparse models in the *binary* format, the one COLMAP writes by
//! default (little-endian throughout):
//!
//! ```text
//! cameras.bin   u64 count, then per camera: u32 CAMERA_ID, i32 MODEL_ID,
//!               u64 WIDTH, u64 HEIGHT, f64 PARAMS[count of the model]
//! images.bin    u64 count, then per image: u32 IMAGE_ID, f64 QW QX QY QZ,
//!               f64 TX TY TZ, u32 CAMERA_ID, NAME (NUL-terminated),
//!               u64 number of POINTS2D, then per point f64 X, f64 Y,
//!               u64 POINT3D_ID (u64::MAX, i.e. −1, for none)
//! points3D.bin  u64 count, then per point: u64 POINT3D_ID, f64 X Y Z,
//!               u8 R G B, f64 ERROR, u64 track length, then per element
//!               u32 IMAGE_ID, u32 POINT2D_IDX
//! ```
//!
//! The records hold what the text format's lines hold, and are checked the
//! same way ([`super::colmap`]): supported camera models only, finite
//! values, positive focal lengths, unit quaternions (normalised), known
//! camera ids, no duplicate ids or names. Errors name the file and the byte
//! offset of the record ([`DataError::Binary`]). Every count is checked
//! against the bytes left before anything is sized by it.

use std::collections::HashMap;
use std::path::Path;

use super::colmap::{
    check_focal, empty_camera, find_model_in, unit_quaternion, unsupported_model, CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint,
    ModelFormat, Point2D, COLMAP_MODEL_IDS,
};
use crate::error::{read_bytes, write_bytes, DataError, Result};

/// File name of the camera list.
pub const CAMERAS_BIN: &str = "cameras.bin";
/// File name of the image list.
pub const IMAGES_BIN: &str = "images.bin";
/// File name of the (optional) 3D point list.
pub const POINTS3D_BIN: &str = "points3D.bin";

/// Smallest camera record: ids, size and the 3 parameters of the smallest model.
const MIN_CAMERA: usize = 4 + 4 + 8 + 8 + 3 * 8;
/// Smallest image record: an empty name (its NUL) and no observation.
const MIN_IMAGE: usize = 4 + 4 * 8 + 3 * 8 + 4 + 1 + 8;
/// One observation of an image.
const POINT2D: usize = 8 + 8 + 8;
/// Smallest point record: an empty track.
const MIN_POINT: usize = 8 + 3 * 8 + 3 + 8 + 8;
/// One track element of a point.
const TRACK_ELEMENT: usize = 4 + 4;

/// A little-endian cursor over a file's bytes that names the file and the
/// offset in its errors.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path) -> Self {
        Self { bytes, pos: 0, path }
    }

    fn left(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn err(&self, at: usize, message: impl Into<String>) -> DataError {
        DataError::binary(self.path, at, message)
    }

    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        if self.left() < N {
            return Err(self.err(self.pos, format!("truncated: {what} needs {N} bytes, {} left", self.left())));
        }
        let mut out = [0; N];
        out.copy_from_slice(&self.bytes[self.pos..self.pos + N]);
        self.pos += N;
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take::<1>(what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(what)?))
    }

    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(what)?))
    }

    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(what)?))
    }

    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(what)?))
    }

    /// A finite f64.
    fn real(&mut self, what: &str) -> Result<f64> {
        let at = self.pos;
        let v = self.f64(what)?;
        if !v.is_finite() {
            return Err(self.err(at, format!("{what} is {v}, not a finite number")));
        }
        Ok(v)
    }

    /// A count of records of at least `min_size` bytes each, refused if the
    /// bytes left cannot hold that many.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(&format!("the number of {what}"))?;
        let most = self.left() / min_size;
        if n > most as u64 {
            return Err(
                self.err(at, format!("truncated or corrupt: {n} {what} need at least {min_size} bytes each, {} bytes left hold at most {most}", self.left()))
            );
        }
        Ok(n as usize)
    }

    /// The bytes up to the next NUL, which is consumed.
    fn c_string(&mut self, what: &str) -> Result<&'a [u8]> {
        let rest = &self.bytes[self.pos..];
        let end = rest.iter().position(|&b| b == 0).ok_or_else(|| self.err(self.pos, format!("truncated: {what} has no terminating NUL")))?;
        self.pos += end + 1;
        Ok(&rest[..end])
    }

    fn finish(&self, what: &str) -> Result<()> {
        if self.left() > 0 {
            return Err(self.err(self.pos, format!("{} unexpected bytes after the last {what}", self.left())));
        }
        Ok(())
    }
}

/// Decodes cameras.bin; `path` names the file in errors.
pub fn decode_cameras_bin(bytes: &[u8], path: &Path) -> Result<Vec<ColmapCamera>> {
    let mut r = Reader::new(bytes, path);
    let n = r.count("cameras", MIN_CAMERA)?;
    let mut cameras = Vec::with_capacity(n);
    let mut offsets: HashMap<u32, usize> = HashMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("CAMERA_ID")?;
        let model_id = r.i32("MODEL_ID")?;
        let model = match CameraModel::from_id(model_id) {
            Some(m) => m,
            None => {
                let message = match COLMAP_MODEL_IDS.iter().find(|(i, _, _)| *i == model_id) {
                    Some((_, name, _)) => unsupported_model(id, name),
                    None => format!("camera {id}: unknown camera model id {model_id} (COLMAP defines 0 to {})", COLMAP_MODEL_IDS.len() - 1),
                };
                return Err(r.err(at, message));
            }
        };
        let (width, height) = (r.u64("WIDTH")?, r.u64("HEIGHT")?);
        if width == 0 || height == 0 {
            return Err(r.err(at, empty_camera(id, width, height)));
        }
        let (Ok(width), Ok(height)) = (usize::try_from(width), usize::try_from(height)) else {
            return Err(r.err(at, format!("camera {id}: size {width}×{height} does not fit in memory")));
        };
        let params = (0..model.num_params()).map(|k| r.real(&format!("camera {id}: parameter {}", k + 1))).collect::<Result<Vec<f64>>>()?;
        let camera = ColmapCamera { id, model, width, height, params };
        check_focal(&camera).map_err(|m| r.err(at, m))?;
        if let Some(first) = offsets.insert(id, at) {
            return Err(r.err(at, format!("duplicate CAMERA_ID {id} (first defined at byte {first})")));
        }
        cameras.push(camera);
    }
    r.finish("camera")?;
    Ok(cameras)
}

/// Decodes images.bin; every CAMERA_ID must be one of `cameras`.
pub fn decode_images_bin(bytes: &[u8], path: &Path, cameras: &[ColmapCamera]) -> Result<Vec<ColmapImage>> {
    let mut r = Reader::new(bytes, path);
    let n = r.count("images", MIN_IMAGE)?;
    let mut images = Vec::with_capacity(n);
    let mut ids: HashMap<u32, usize> = HashMap::new();
    let mut names: HashMap<String, usize> = HashMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("IMAGE_ID")?;
        let mut qvec = [0.0; 4];
        for (q, what) in qvec.iter_mut().zip(["QW", "QX", "QY", "QZ"]) {
            *q = r.f64(what)?;
        }
        let qvec = unit_quaternion(id, qvec).map_err(|m| r.err(at, m))?;
        let mut tvec = [0.0; 3];
        for (t, what) in tvec.iter_mut().zip(["TX", "TY", "TZ"]) {
            *t = r.real(&format!("image {id}: {what}"))?;
        }
        let camera_id = r.u32("CAMERA_ID")?;
        if !cameras.iter().any(|c| c.id == camera_id) {
            return Err(r.err(at, format!("image {id} refers to camera {camera_id}, which {CAMERAS_BIN} does not define")));
        }
        let name = r.c_string("NAME")?;
        let name = std::str::from_utf8(name).map_err(|_| r.err(at, format!("image {id}: NAME is not UTF-8")))?.to_string();
        if name.is_empty() {
            return Err(r.err(at, format!("image {id}: NAME is empty")));
        }
        let count = r.count(&format!("POINTS2D of image {id}"), POINT2D)?;
        let mut points2d = Vec::with_capacity(count);
        for _ in 0..count {
            let x = r.real("POINTS2D X")?;
            let y = r.real("POINTS2D Y")?;
            let pid = r.u64("POINT3D_ID")?;
            points2d.push(Point2D { xy: [x, y], point3d_id: (pid != u64::MAX).then_some(pid) });
        }
        if let Some(first) = ids.insert(id, at) {
            return Err(r.err(at, format!("duplicate IMAGE_ID {id} (first defined at byte {first})")));
        }
        if let Some(first) = names.insert(name.clone(), at) {
            return Err(r.err(at, format!("duplicate image NAME `{name}` (first listed at byte {first})")));
        }
        images.push(ColmapImage { id, qvec, tvec, camera_id, name, points2d });
    }
    r.finish("image")?;
    Ok(images)
}

/// Decodes points3D.bin; `path` names the file in errors.
pub fn decode_points3d_bin(bytes: &[u8], path: &Path) -> Result<Vec<ColmapPoint>> {
    let mut r = Reader::new(bytes, path);
    let n = r.count("points", MIN_POINT)?;
    let mut points = Vec::with_capacity(n);
    let mut ids: HashMap<u64, usize> = HashMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u64("POINT3D_ID")?;
        let xyz = [r.real("X")?, r.real("Y")?, r.real("Z")?];
        let rgb = [r.u8("R")?, r.u8("G")?, r.u8("B")?];
        let error = r.real("ERROR")?;
        let length = r.count(&format!("track elements of point {id}"), TRACK_ELEMENT)?;
        let mut track = Vec::with_capacity(length);
        for _ in 0..length {
            track.push((r.u32("IMAGE_ID")?, r.u32("POINT2D_IDX")?));
        }
        if let Some(first) = ids.insert(id, at) {
            return Err(r.err(at, format!("duplicate POINT3D_ID {id} (first defined at byte {first})")));
        }
        points.push(ColmapPoint { id, xyz, rgb, error, track });
    }
    r.finish("point")?;
    Ok(points)
}

/// Reads cameras.bin.
pub fn read_cameras_bin(path: &Path) -> Result<Vec<ColmapCamera>> {
    decode_cameras_bin(&read_bytes(path)?, path)
}

/// Reads images.bin; every CAMERA_ID must be one of `cameras`.
pub fn read_images_bin(path: &Path, cameras: &[ColmapCamera]) -> Result<Vec<ColmapImage>> {
    decode_images_bin(&read_bytes(path)?, path, cameras)
}

/// Reads points3D.bin.
pub fn read_points3d_bin(path: &Path) -> Result<Vec<ColmapPoint>> {
    decode_points3d_bin(&read_bytes(path)?, path)
}

/// Reads a binary model from `dir` or its `sparse/` or `sparse/0/`
/// subfolder ([`find_model_in`]); points3D.bin is optional.
pub fn read_colmap_binary(dir: &Path) -> Result<ColmapModel> {
    let dir = find_model_in(dir, ModelFormat::Binary)?;
    let cameras = read_cameras_bin(&dir.join(CAMERAS_BIN))?;
    let images = read_images_bin(&dir.join(IMAGES_BIN), &cameras)?;
    let points_path = dir.join(POINTS3D_BIN);
    let points = if points_path.is_file() { read_points3d_bin(&points_path)? } else { Vec::new() };
    Ok(ColmapModel { cameras, images, points })
}

/// cameras.bin bytes of a model.
pub fn encode_cameras_bin(cameras: &[ColmapCamera]) -> Vec<u8> {
    let mut out = (cameras.len() as u64).to_le_bytes().to_vec();
    for c in cameras {
        out.extend_from_slice(&c.id.to_le_bytes());
        out.extend_from_slice(&c.model.id().to_le_bytes());
        out.extend_from_slice(&(c.width as u64).to_le_bytes());
        out.extend_from_slice(&(c.height as u64).to_le_bytes());
        for p in &c.params {
            out.extend_from_slice(&p.to_le_bytes());
        }
    }
    out
}

/// images.bin bytes of a model.
pub fn encode_images_bin(images: &[ColmapImage]) -> Vec<u8> {
    let mut out = (images.len() as u64).to_le_bytes().to_vec();
    for im in images {
        out.extend_from_slice(&im.id.to_le_bytes());
        for v in im.qvec.iter().chain(&im.tvec) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&im.camera_id.to_le_bytes());
        out.extend_from_slice(im.name.as_bytes());
        out.push(0);
        out.extend_from_slice(&(im.points2d.len() as u64).to_le_bytes());
        for p in &im.points2d {
            out.extend_from_slice(&p.xy[0].to_le_bytes());
            out.extend_from_slice(&p.xy[1].to_le_bytes());
            out.extend_from_slice(&p.point3d_id.unwrap_or(u64::MAX).to_le_bytes());
        }
    }
    out
}

/// points3D.bin bytes of a model.
pub fn encode_points3d_bin(points: &[ColmapPoint]) -> Vec<u8> {
    let mut out = (points.len() as u64).to_le_bytes().to_vec();
    for p in points {
        out.extend_from_slice(&p.id.to_le_bytes());
        for v in &p.xyz {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&p.rgb);
        out.extend_from_slice(&p.error.to_le_bytes());
        out.extend_from_slice(&(p.track.len() as u64).to_le_bytes());
        for (image, idx) in &p.track {
            out.extend_from_slice(&image.to_le_bytes());
            out.extend_from_slice(&idx.to_le_bytes());
        }
    }
    out
}

/// Writes cameras.bin, images.bin and points3D.bin (possibly with no point)
/// into `dir`, creating it.
pub fn write_colmap_binary(dir: &Path, model: &ColmapModel) -> Result<()> {
    write_bytes(&dir.join(CAMERAS_BIN), &encode_cameras_bin(&model.cameras))?;
    write_bytes(&dir.join(IMAGES_BIN), &encode_images_bin(&model.images))?;
    write_bytes(&dir.join(POINTS3D_BIN), &encode_points3d_bin(&model.points))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::colmap::{parse_cameras_txt, parse_images_txt, read_colmap, read_colmap_text, write_colmap_text};

    fn model() -> ColmapModel {
        let cameras =
            parse_cameras_txt("1 PINHOLE 64 48 50 52 32 24\n2 SIMPLE_RADIAL 64 48 55 32 24 0.01\n3 OPENCV 8 6 5 6 4 3 0.1 -0.01 0.001 0.002\n", Path::new("c"))
                .unwrap();
        let images = parse_images_txt(
            "1 1 0 0 0 0.5 0 0 1 a.png\n10.5 3.25 -1 11 12 7\n2 0.7071067811865476 0 0.7071067811865476 0 1 2 3 2 sub dir/b c.png\n\n",
            Path::new("i"),
            &cameras,
        )
        .unwrap();
        let points = vec![
            ColmapPoint { id: 7, xyz: [0.1, -2.0, 3.0e5], rgb: [1, 2, 255], error: 0.25, track: vec![(1, 1), (2, 0)] },
            ColmapPoint { id: 9, xyz: [1.0 / 3.0, 0.0, 1.0], rgb: [0, 0, 0], error: -1.0, track: vec![] },
        ];
        ColmapModel { cameras, images, points }
    }

    #[test]
    fn binary_model_round_trips_and_matches_the_text_one() {
        let m = model();
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("sparse/0");
        write_colmap_binary(&dir, &m).unwrap();
        assert_eq!(read_colmap_binary(root.path()).unwrap(), m);
        assert_eq!(read_colmap(root.path()).unwrap(), m);
        write_colmap_text(&root.path().join("txt"), &m).unwrap();
        assert_eq!(read_colmap_text(&root.path().join("txt")).unwrap(), read_colmap_binary(&dir).unwrap());
        // points3D.bin is optional.
        std::fs::remove_file(dir.join(POINTS3D_BIN)).unwrap();
        assert!(read_colmap_binary(root.path()).unwrap().points.is_empty());
    }

    #[test]
    fn hand_made_records_decode_as_colmap_lays_them_out() {
        // One SIMPLE_PINHOLE camera, id 5, 40×30, f 35, principal point (20, 15).
        let mut cams = 1u64.to_le_bytes().to_vec();
        cams.extend_from_slice(&5i32.to_le_bytes());
        cams.extend_from_slice(&0i32.to_le_bytes());
        cams.extend_from_slice(&40u64.to_le_bytes());
        cams.extend_from_slice(&30u64.to_le_bytes());
        for p in [35.0f64, 20.0, 15.0] {
            cams.extend_from_slice(&p.to_le_bytes());
        }
        let cameras = decode_cameras_bin(&cams, Path::new("cameras.bin")).unwrap();
        assert_eq!(cameras, vec![ColmapCamera { id: 5, model: CameraModel::SimplePinhole, width: 40, height: 30, params: vec![35.0, 20.0, 15.0] }]);
        // One image with an observation of no point (−1 as i64).
        let mut ims = 1u64.to_le_bytes().to_vec();
        ims.extend_from_slice(&3i32.to_le_bytes());
        for v in [1.0f64, 0.0, 0.0, 0.0, 0.5, -1.0, 2.0] {
            ims.extend_from_slice(&v.to_le_bytes());
        }
        ims.extend_from_slice(&5i32.to_le_bytes());
        ims.extend_from_slice(b"x/y.jpg\0");
        ims.extend_from_slice(&1u64.to_le_bytes());
        ims.extend_from_slice(&1.5f64.to_le_bytes());
        ims.extend_from_slice(&2.5f64.to_le_bytes());
        ims.extend_from_slice(&(-1i64).to_le_bytes());
        let images = decode_images_bin(&ims, Path::new("images.bin"), &cameras).unwrap();
        assert_eq!(images[0].name, "x/y.jpg");
        assert_eq!((images[0].tvec, images[0].camera_id), ([0.5, -1.0, 2.0], 5));
        assert_eq!(images[0].points2d, vec![Point2D { xy: [1.5, 2.5], point3d_id: None }]);
        assert_eq!(encode_images_bin(&images), ims);
        assert_eq!(encode_cameras_bin(&cameras), cams);
    }

    /// The error of decoding `bytes` as `file`, with the model's cameras.
    fn err(file: &str, bytes: &[u8]) -> (u64, String) {
        let cameras = model().cameras;
        let path = Path::new("/m").join(file);
        let r = match file {
            CAMERAS_BIN => decode_cameras_bin(bytes, &path).map(|_| ()),
            IMAGES_BIN => decode_images_bin(bytes, &path, &cameras).map(|_| ()),
            _ => decode_points3d_bin(bytes, &path).map(|_| ()),
        };
        match r.unwrap_err() {
            e @ DataError::Binary { offset, .. } => {
                let msg = e.to_string();
                assert!(msg.starts_with(&format!("/m/{file} at byte {offset}: ")), "{msg}");
                (offset, msg)
            }
            other => panic!("expected a binary-format error, got {other}"),
        }
    }

    #[test]
    fn malformed_records_name_the_file_the_offset_and_the_problem() {
        let m = model();
        let cams = encode_cameras_bin(&m.cameras);
        // Counts beyond the bytes present are refused before sizing anything.
        for (file, bytes) in [(CAMERAS_BIN, &cams), (IMAGES_BIN, &encode_images_bin(&m.images)), (POINTS3D_BIN, &encode_points3d_bin(&m.points))] {
            let mut huge = bytes.clone();
            huge[..8].copy_from_slice(&(1u64 << 62).to_le_bytes());
            let (offset, msg) = err(file, &huge);
            assert!(offset == 0 && msg.contains("4611686018427387904") && msg.contains("at most"), "{msg}");
            let (_, msg) = err(file, &bytes[..bytes.len() - 1]);
            assert!(msg.contains("truncated"), "{msg}");
            let mut extra = bytes.clone();
            extra.push(0);
            assert!(err(file, &extra).1.contains("1 unexpected bytes"));
        }
        // Camera 2 starts after the count and camera 1 (4 + 4 + 8 + 8 + 4 · 8 bytes).
        let second = 8 + 56;
        let mut fisheye = cams.clone();
        fisheye[second + 4..second + 8].copy_from_slice(&5i32.to_le_bytes());
        let (offset, msg) = err(CAMERAS_BIN, &fisheye);
        assert!(offset == second as u64 && msg.contains("OPENCV_FISHEYE") && msg.contains("colmap image_undistorter"), "{msg}");
        let mut unknown = cams.clone();
        unknown[second + 4..second + 8].copy_from_slice(&99i32.to_le_bytes());
        assert!(err(CAMERAS_BIN, &unknown).1.contains("unknown camera model id 99"));
        let mut nan = cams.clone();
        nan[second + 24..second + 32].copy_from_slice(&f64::NAN.to_le_bytes());
        let (_, msg) = err(CAMERAS_BIN, &nan);
        assert!(msg.contains("camera 2: parameter 1 is NaN, not a finite number"), "{msg}");
        let mut zero_f = cams.clone();
        zero_f[second + 24..second + 32].copy_from_slice(&0f64.to_le_bytes());
        assert!(err(CAMERAS_BIN, &zero_f).1.contains("focal length must be positive"));
        let mut dup = cams.clone();
        dup[second..second + 4].copy_from_slice(&1u32.to_le_bytes());
        assert!(err(CAMERAS_BIN, &dup).1.contains("duplicate CAMERA_ID 1 (first defined at byte 8)"));

        // Image quaternions: NaN is not a zero quaternion, and both are refused.
        let image = |qvec: [f64; 4], camera_id: u32| {
            encode_images_bin(&[ColmapImage { id: 4, qvec, tvec: [0.0; 3], camera_id, name: "a.png".into(), points2d: vec![] }])
        };
        let (offset, msg) = err(IMAGES_BIN, &image([f64::NAN, 0.0, 0.0, 0.0], 1));
        assert!(offset == 8 && msg.contains("image 4") && msg.contains("not finite") && !msg.contains("norm"), "{msg}");
        let (_, msg) = err(IMAGES_BIN, &image([0.0; 4], 1));
        assert!(msg.contains("norm 0") && !msg.contains("finite"), "{msg}");
        assert!(err(IMAGES_BIN, &image([1.0, 0.0, 0.0, 0.0], 9)).1.contains("camera 9, which cameras.bin does not define"));
        // The name's NUL and the count after it overwritten: no NUL is left.
        let mut nameless = image([1.0, 0.0, 0.0, 0.0], 1);
        let end = nameless.len();
        nameless[end - 9..].fill(b'x');
        assert!(err(IMAGES_BIN, &nameless).1.contains("no terminating NUL"));
    }
}
