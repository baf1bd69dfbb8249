//! The dataset-independent sample: a reference view, its sources, cameras and
//! the reference ground truth.

use std::fmt;

use crate::geometry::{relative_pose, Mat3, Mat4};

/// An RGB image, planar CHW, values in [0, 1] (before any normalisation).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `3 · height · width` values: all of R, then G, then B, each row-major.
    pub data: Vec<f32>,
}

impl Image {
    /// A black image.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0.0; 3 * width * height] }
    }

    /// Value of channel `c` at column `x`, row `y`.
    pub fn at(&self, c: usize, x: usize, y: usize) -> f32 {
        self.data[(c * self.height + y) * self.width + x]
    }

    /// Mutable value of channel `c` at column `x`, row `y`.
    pub fn at_mut(&mut self, c: usize, x: usize, y: usize) -> &mut f32 {
        &mut self.data[(c * self.height + y) * self.width + x]
    }
}

/// A depth map with its validity mask, row-major H×W.
///
/// Invariant: `valid[i]` ⇔ `values[i]` is finite and > 0 and no protocol mask
/// removed it; invalid pixels hold 0, so NaN or ±inf never leave a loader.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Depth along the optical axis (z), in the dataset's unit; 0 where invalid.
    pub values: Vec<f32>,
    /// Where the depth is ground truth.
    pub valid: Vec<bool>,
}

impl DepthMap {
    /// Builds a map from raw values: NaN, ±inf and ≤ 0 become invalid zeros.
    pub fn from_raw(width: usize, height: usize, raw: Vec<f32>) -> Self {
        assert_eq!(raw.len(), width * height, "depth map of {width}×{height} needs {} values", width * height);
        let valid: Vec<bool> = raw.iter().map(|d| d.is_finite() && *d > 0.0).collect();
        let values = raw.into_iter().zip(&valid).map(|(d, &ok)| if ok { d } else { 0.0 }).collect();
        Self { width, height, values, valid }
    }

    /// A map with no valid pixel (datasets without ground truth).
    pub fn empty(width: usize, height: usize) -> Self {
        Self { width, height, values: vec![0.0; width * height], valid: vec![false; width * height] }
    }

    /// Marks pixels invalid where `reject(depth)` holds (protocol masks such
    /// as TartanAir's 100 m limit).
    pub fn mask_where(&mut self, reject: impl Fn(f32) -> bool) {
        for (d, ok) in self.values.iter_mut().zip(self.valid.iter_mut()) {
            if *ok && reject(*d) {
                *ok = false;
                *d = 0.0;
            }
        }
    }

    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}

/// Which dataset a sample comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DatasetKind {
    /// BlendedMVS (low-res set).
    BlendedMvs,
    /// DTU, MVSNet preprocessing.
    Dtu,
    /// TartanAir v1.
    TartanAir,
    /// UnrealStereo4K.
    UnrealStereo4k,
    /// A COLMAP reconstruction (a user's own posed photos, no ground truth).
    Colmap,
    /// A nerfstudio / instant-ngp `transforms.json` (optional depth).
    Nerfstudio,
    /// A posed video folder: frames, `K.txt`, `poses.txt` (optional depth).
    PosedVideo,
}

impl DatasetKind {
    /// Lower-case name used in ids and file names.
    pub fn name(self) -> &'static str {
        match self {
            DatasetKind::BlendedMvs => "blendedmvs",
            DatasetKind::Dtu => "dtu",
            DatasetKind::TartanAir => "tartanair",
            DatasetKind::UnrealStereo4k => "unrealstereo4k",
            DatasetKind::Colmap => "colmap",
            DatasetKind::Nerfstudio => "nerfstudio",
            DatasetKind::PosedVideo => "posed-video",
        }
    }
}

/// One view of a scene: a view/frame index and the camera that took it
/// (0 except UnrealStereo4K's right camera, 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ViewId {
    /// View id (BlendedMVS, DTU: as in pair.txt) or frame index.
    pub index: usize,
    /// Camera of a rig.
    pub camera: usize,
}

impl ViewId {
    /// View `index` of camera 0.
    pub fn new(index: usize) -> Self {
        Self { index, camera: 0 }
    }
}

/// Where a sample comes from.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct SampleId {
    /// Dataset.
    pub dataset: DatasetKind,
    /// Scan / scene / trajectory, e.g. `5b7a3890fc8fcf6781e2593a`, `scan1`,
    /// `abandonedfactory/Easy/P011`, `00003`.
    pub scene: String,
    /// The reference view.
    pub reference: ViewId,
    /// The source views, in the order of the sample's sources.
    pub sources: Vec<ViewId>,
    /// DTU's light index, if any.
    pub light: Option<usize>,
}

impl fmt::Display for SampleId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let view = |v: &ViewId| if v.camera == 0 { format!("{}", v.index) } else { format!("{}c{}", v.index, v.camera) };
        write!(f, "{}/{}/{}", self.dataset.name(), self.scene, view(&self.reference))?;
        if let Some(l) = self.light {
            write!(f, "/l{l}")?;
        }
        let sources: Vec<String> = self.sources.iter().map(view).collect();
        write!(f, " [{}]", sources.join(" "))
    }
}

/// A multi-view depth sample.
#[derive(Clone, Debug, PartialEq)]
pub struct MultiViewSample {
    /// The reference image.
    pub reference: Image,
    /// The source images, same size as the reference.
    pub sources: Vec<Image>,
    /// K of every view, reference first, in pixels of the sample's resolution.
    pub intrinsics: Vec<Mat3>,
    /// World-to-camera extrinsics of every view, reference first.
    pub extrinsics: Vec<Mat4>,
    /// Ground-truth depth of the reference.
    pub depth: DepthMap,
    /// The factor depths and translations were divided by (pose
    /// normalisation); 1 when untouched. Multiply predictions by it to get
    /// the dataset's unit back.
    pub scale: f64,
    /// Where the sample comes from.
    pub id: SampleId,
}

impl MultiViewSample {
    /// Width of every image.
    pub fn width(&self) -> usize {
        self.reference.width
    }

    /// Height of every image.
    pub fn height(&self) -> usize {
        self.reference.height
    }

    /// Number of source views.
    pub fn num_sources(&self) -> usize {
        self.sources.len()
    }

    /// T_src_from_ref = E_src · E_ref⁻¹ for each source, in source order.
    pub fn poses(&self) -> Vec<Mat4> {
        self.extrinsics[1..].iter().map(|e| relative_pose(&self.extrinsics[0], e)).collect()
    }

    /// Checks the invariants every loader and transform keeps: all images of
    /// one size, one camera per view, depth of the image size.
    pub fn check(&self) -> Result<(), String> {
        let (w, h) = (self.width(), self.height());
        for (i, s) in self.sources.iter().enumerate() {
            if (s.width, s.height) != (w, h) {
                return Err(format!("{}: source {i} is {}×{}, reference {w}×{h}", self.id, s.width, s.height));
            }
        }
        let views = self.sources.len() + 1;
        if self.intrinsics.len() != views || self.extrinsics.len() != views {
            return Err(format!("{}: {views} views but {} K and {} E", self.id, self.intrinsics.len(), self.extrinsics.len()));
        }
        if (self.depth.width, self.depth.height) != (w, h) {
            return Err(format!("{}: depth {}×{}, image {w}×{h}", self.id, self.depth.width, self.depth.height));
        }
        Ok(())
    }
}

/// Depth of a map at a sub-pixel position: bilinear when the four
/// neighbours are valid, else the nearest pixel if valid.
pub fn sample_depth(depth: &DepthMap, u: f64, v: f64) -> Option<f64> {
    let (w, h) = (depth.width, depth.height);
    if !(u >= -0.5 && v >= -0.5 && u < w as f64 - 0.5 && v < h as f64 - 0.5) {
        return None;
    }
    let (x0, y0) = (u.floor(), v.floor());
    if x0 >= 0.0 && y0 >= 0.0 && (x0 as usize) + 1 < w && (y0 as usize) + 1 < h {
        let (x0, y0) = (x0 as usize, y0 as usize);
        let idx = [y0 * w + x0, y0 * w + x0 + 1, (y0 + 1) * w + x0, (y0 + 1) * w + x0 + 1];
        if idx.iter().all(|&i| depth.valid[i]) {
            let (ax, ay) = (u - x0 as f64, v - y0 as f64);
            let d = |i: usize| f64::from(depth.values[idx[i]]);
            return Some((d(0) * (1.0 - ax) + d(1) * ax) * (1.0 - ay) + (d(2) * (1.0 - ax) + d(3) * ax) * ay);
        }
    }
    let (x, y) = ((u.round() as usize).min(w - 1), (v.round() as usize).min(h - 1));
    let i = y * w + x;
    depth.valid[i].then(|| f64::from(depth.values[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_and_non_positive_depth_is_invalid_zero() {
        let d = DepthMap::from_raw(5, 1, vec![1.5, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -2.0]);
        assert_eq!(d.valid, vec![true, false, false, false, false]);
        assert_eq!(d.values, vec![1.5, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(d.valid_count(), 1);
    }

    #[test]
    fn mask_where_invalidates_and_zeroes() {
        let mut d = DepthMap::from_raw(3, 1, vec![50.0, 150.0, 0.0]);
        d.mask_where(|z| z > 100.0);
        assert_eq!(d.valid, vec![true, false, false]);
        assert_eq!(d.values, vec![50.0, 0.0, 0.0]);
    }

    #[test]
    fn image_indexing_is_planar_chw() {
        let mut im = Image::zeros(4, 2);
        *im.at_mut(2, 3, 1) = 0.5;
        assert_eq!(im.data[2 * 8 + 4 + 3], 0.5);
        assert_eq!(im.at(2, 3, 1), 0.5);
    }

    #[test]
    fn id_display_names_everything() {
        let id = SampleId {
            dataset: DatasetKind::Dtu,
            scene: "scan3".into(),
            reference: ViewId::new(12),
            sources: vec![ViewId::new(11), ViewId { index: 12, camera: 1 }],
            light: Some(3),
        };
        assert_eq!(id.to_string(), "dtu/scan3/12/l3 [11 12c1]");
    }

    #[test]
    fn fusion_depth_sampling_is_bilinear_or_nearest() {
        let d = DepthMap::from_raw(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 0.0]);
        assert!((sample_depth(&d, 0.5, 0.5).unwrap() - 3.0).abs() < 1e-12);
        // A neighbour is invalid: nearest.
        assert_eq!(sample_depth(&d, 1.6, 0.4), Some(3.0));
        assert_eq!(sample_depth(&d, 1.9, 0.9), None);
        assert_eq!(sample_depth(&d, -0.6, 0.0), None);
        assert_eq!(sample_depth(&d, 2.4, 0.0), Some(3.0));
    }
}
