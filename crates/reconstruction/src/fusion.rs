//! Point clouds from per-view depth maps with MVSNet's geometric
//! consistency filter.
//!
//! For a reference pixel p with depth d: back-project, project into view j,
//! read j's depth there (bilinear when the four neighbours are valid, else
//! nearest), back-project that and reproject into the reference, giving p'
//! and d'. The pixel is consistent in j when |p − p'| < `max_reproj_px` and
//! |d' − d| / d < `max_rel_depth`; it is kept when consistent in at least
//! `min_views` views other than the reference. Every view is a reference in
//! turn (so a surface seen by many views appears once per view, as in
//! MVSNet's fusion).

use ramdepth_data::camera::Camera;
use ramdepth_data::error::{DataError, Result};
use ramdepth_data::formats::raster::to_u8;
use ramdepth_data::geometry::{backproject, invert3, invert_rigid, mul4, project, transform_point, Mat3, Mat4};
use ramdepth_data::sample::{sample_depth, DepthMap, Image};

/// Thresholds of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionOptions {
    /// Largest reprojection error in reference pixels.
    pub max_reproj_px: f64,
    /// Largest relative depth difference |d' − d| / d.
    pub max_rel_depth: f64,
    /// Other views a pixel must be consistent in to be kept.
    pub min_views: usize,
    /// Place a kept point at the mean of d and its consistent d' (MVSNet)
    /// rather than at d.
    pub average_depth: bool,
}

impl Default for FusionOptions {
    /// 1 px, 1 %, 2 views, averaged.
    fn default() -> Self {
        Self { max_reproj_px: 1.0, max_rel_depth: 0.01, min_views: 2, average_depth: true }
    }
}

/// A coloured point cloud (what [`ramdepth_data::formats::ply::write_ply`] writes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// World positions.
    pub points: Vec<[f32; 3]>,
    /// 8-bit colours of the reference pixels.
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there is no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The per-pixel outcome of the filter for one reference view.
#[derive(Clone, Debug, PartialEq)]
pub struct ConsistencyMap {
    /// Width of the reference.
    pub width: usize,
    /// Height of the reference.
    pub height: usize,
    /// Other views each pixel is consistent in (0 where its depth is invalid).
    pub counts: Vec<usize>,
    /// d, or the mean of d and the consistent d' values; 0 where invalid.
    pub fused_depth: Vec<f64>,
}

impl ConsistencyMap {
    /// Pixels consistent in at least `min_views` other views.
    pub fn kept(&self, min_views: usize) -> usize {
        self.counts.iter().zip(&self.fused_depth).filter(|(c, d)| **c >= min_views && **d > 0.0).count()
    }
}

fn check_inputs(cameras: &[Camera], depths: &[DepthMap], images: Option<&[Image]>) -> Result<()> {
    if cameras.len() != depths.len() || images.is_some_and(|i| i.len() != cameras.len()) {
        return Err(DataError::Invalid(format!(
            "fusion: {} cameras, {} depth maps and {} images",
            cameras.len(),
            depths.len(),
            images.map_or(cameras.len(), |i| i.len())
        )));
    }
    for (v, (c, d)) in cameras.iter().zip(depths).enumerate() {
        if (d.width, d.height) != (c.width, c.height) {
            return Err(DataError::Invalid(format!("fusion: depth map {v} is {}×{}, its camera {}×{}", d.width, d.height, c.width, c.height)));
        }
        if let Some(img) = images.map(|i| &i[v]) {
            if (img.width, img.height) != (c.width, c.height) {
                return Err(DataError::Invalid(format!("fusion: image {v} is {}×{}, its camera {}×{}", img.width, img.height, c.width, c.height)));
            }
        }
        if invert3(&c.k).is_none() {
            return Err(DataError::Invalid(format!("fusion: camera {v} has a singular K")));
        }
    }
    Ok(())
}

struct Other<'a> {
    k: Mat3,
    k_inv: Mat3,
    ref_to_j: Mat4,
    j_to_ref: Mat4,
    depth: &'a DepthMap,
}

/// The filter's outcome for every pixel of view `reference`.
pub fn consistency(cameras: &[Camera], depths: &[DepthMap], reference: usize, options: &FusionOptions) -> Result<ConsistencyMap> {
    check_inputs(cameras, depths, None)?;
    let r = &cameras[reference];
    let k_inv = invert3(&r.k).expect("checked");
    let others: Vec<Other> = (0..cameras.len())
        .filter(|&j| j != reference)
        .map(|j| {
            let c = &cameras[j];
            let ref_to_j = mul4(&c.e, &invert_rigid(&r.e));
            Other { k: c.k, k_inv: invert3(&c.k).expect("checked"), ref_to_j, j_to_ref: invert_rigid(&ref_to_j), depth: &depths[j] }
        })
        .collect();
    let (w, h) = (r.width, r.height);
    let dm = &depths[reference];
    let mut counts = vec![0usize; w * h];
    let mut fused = vec![0.0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !dm.valid[i] {
                continue;
            }
            let d = f64::from(dm.values[i]);
            let p_ref = backproject(&k_inv, x as f64, y as f64, d);
            let (mut n, mut sum) = (0usize, d);
            for o in &others {
                let p_j = transform_point(&o.ref_to_j, p_ref);
                let Some((u, v)) = project(&o.k, p_j) else { continue };
                let Some(dj) = sample_depth(o.depth, u, v) else { continue };
                let back = transform_point(&o.j_to_ref, backproject(&o.k_inv, u, v, dj));
                let Some((xr, yr)) = project(&r.k, back) else { continue };
                let err = ((xr - x as f64).powi(2) + (yr - y as f64).powi(2)).sqrt();
                if err < options.max_reproj_px && (back[2] - d).abs() / d < options.max_rel_depth {
                    n += 1;
                    sum += back[2];
                }
            }
            counts[i] = n;
            fused[i] = if options.average_depth { sum / (n + 1) as f64 } else { d };
        }
    }
    Ok(ConsistencyMap { width: w, height: h, counts, fused_depth: fused })
}

/// Appends the kept points of view `reference` to `cloud`; returns how many.
pub fn fuse_view(
    cameras: &[Camera],
    depths: &[DepthMap],
    images: &[Image],
    reference: usize,
    options: &FusionOptions,
    cloud: &mut PointCloud,
) -> Result<usize> {
    check_inputs(cameras, depths, Some(images))?;
    let map = consistency(cameras, depths, reference, options)?;
    let r = &cameras[reference];
    let (k_inv, to_world) = (invert3(&r.k).expect("checked"), invert_rigid(&r.e));
    let img = &images[reference];
    let plane = r.width * r.height;
    let before = cloud.len();
    for y in 0..r.height {
        for x in 0..r.width {
            let i = y * r.width + x;
            if map.counts[i] < options.min_views || map.fused_depth[i] <= 0.0 {
                continue;
            }
            let p = transform_point(&to_world, backproject(&k_inv, x as f64, y as f64, map.fused_depth[i]));
            cloud.points.push(p.map(|v| v as f32));
            cloud.colors.push([0, 1, 2].map(|c| to_u8(img.data[c * plane + i])));
        }
    }
    Ok(cloud.len() - before)
}

/// The fused cloud of every view in turn.
pub fn fuse(cameras: &[Camera], depths: &[DepthMap], images: &[Image], options: &FusionOptions) -> Result<PointCloud> {
    let mut cloud = PointCloud::default();
    for reference in 0..cameras.len() {
        fuse_view(cameras, depths, images, reference, options, &mut cloud)?;
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ramdepth_data::camera::{look_at, pinhole};
    use ramdepth_data::geometry::IDENTITY4;
    use rand::{Rng, SeedableRng};

    /// Exact depth of the world plane z = 0 seen by a camera.
    fn plane_depth(cam: &Camera) -> DepthMap {
        let k_inv = cam.k_inv();
        let o = cam.centre();
        let raw = (0..cam.width * cam.height)
            .map(|i| {
                let d = cam.ray(&k_inv, (i % cam.width) as f64, (i / cam.width) as f64);
                let t = -o[2] / d[2];
                if t > 0.0 {
                    t as f32
                } else {
                    0.0
                }
            })
            .collect();
        DepthMap::from_raw(cam.width, cam.height, raw)
    }

    fn plane_rig() -> Vec<Camera> {
        let k = pinhole(64, 48, 60.0, (0.0, 0.0));
        [[0.0, -3.0, 4.0], [0.4, -3.0, 4.0], [-0.3, -3.2, 4.1], [0.1, -2.7, 3.9]]
            .iter()
            .map(|c| Camera { k, e: look_at(*c, [0.0, 0.0, 0.0], 0.0), width: 64, height: 48 })
            .collect()
    }

    /// Reference pixels that land inside at least `n` other views.
    fn visible_in(cams: &[Camera], depths: &[DepthMap], reference: usize, n: usize) -> usize {
        let r = &cams[reference];
        let (k_inv, to_world) = (r.k_inv(), invert_rigid(&r.e));
        (0..r.width * r.height)
            .filter(|&i| {
                let d = f64::from(depths[reference].values[i]);
                let world = transform_point(&to_world, backproject(&k_inv, (i % r.width) as f64, (i / r.width) as f64, d));
                let seen = (0..cams.len())
                    .filter(|&j| j != reference)
                    .filter(|&j| project(&cams[j].k, transform_point(&cams[j].e, world)).is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u <= 63.0 && v <= 47.0))
                    .count();
                seen >= n
            })
            .count()
    }

    #[test]
    fn fusion_keeps_nearly_all_points_of_perfect_depth() {
        let cams = plane_rig();
        let depths: Vec<DepthMap> = cams.iter().map(plane_depth).collect();
        let images = vec![Image::zeros(64, 48); cams.len()];
        let opts = FusionOptions::default();
        for reference in 0..cams.len() {
            let map = consistency(&cams, &depths, reference, &opts).unwrap();
            let expected = visible_in(&cams, &depths, reference, 2);
            let kept = map.kept(2);
            assert!(expected > 64 * 48 / 2, "the rig must overlap");
            assert!(kept as f64 >= 0.98 * expected as f64 && kept <= 64 * 48, "view {reference}: kept {kept} of {expected}");
        }
        // Kept points lie on the plane z = 0: exactly at the reference depth,
        // within the 1 % tolerance when averaged (nearest reads at the
        // image borders are off by up to half a pixel's depth change).
        let max_z = |c: &PointCloud| c.points.iter().map(|p| p[2].abs()).fold(0.0f32, f32::max);
        let exact = fuse(&cams, &depths, &images, &FusionOptions { average_depth: false, ..opts }).unwrap();
        assert!(exact.len() > 4 * 64 * 48 / 2);
        assert!(max_z(&exact) < 1e-4, "{}", max_z(&exact));
        let averaged = fuse(&cams, &depths, &images, &opts).unwrap();
        assert_eq!(averaged.len(), exact.len());
        assert!(max_z(&averaged) < 0.05, "{}", max_z(&averaged));
    }

    #[test]
    fn fusion_drops_points_that_rely_on_a_corrupted_view() {
        let cams: Vec<Camera> = plane_rig().into_iter().take(3).collect();
        let mut depths: Vec<DepthMap> = cams.iter().map(plane_depth).collect();
        let opts = FusionOptions::default();
        let clean = consistency(&cams, &depths, 0, &opts).unwrap().kept(2);
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(3);
        // 5–15 % too far: no bilinear read of it can average back to the truth.
        for d in depths[2].values.iter_mut() {
            *d *= 1.05 + 0.1 * rng.random::<f32>();
        }
        let noisy = consistency(&cams, &depths, 0, &opts).unwrap();
        assert!(clean > 1000);
        assert!(noisy.kept(2) < clean / 50, "kept {} of {clean}", noisy.kept(2));
        // One consistent view still suffices when asked for one.
        assert!(noisy.kept(1) as f64 > 0.95 * clean as f64, "{} vs {clean}", noisy.kept(1));
    }

    #[test]
    fn fusion_counts_match_a_hand_case() {
        // 6×3 images, f = 10, depth 1 everywhere. View 1 is 0.2 to the right:
        // reference column x lands on column x − 2 there. View 2 is the
        // reference itself with an invalid pixel and a wrong one.
        let k = [[10.0, 0.0, 2.5], [0.0, 10.0, 1.0], [0.0, 0.0, 1.0]];
        let mut right = IDENTITY4;
        right[0][3] = -0.2;
        let cams: Vec<Camera> = [IDENTITY4, right, IDENTITY4].iter().map(|e| Camera { k, e: *e, width: 6, height: 3 }).collect();
        let mut depths = vec![DepthMap::from_raw(6, 3, vec![1.0; 18]); 3];
        // View 1, column 1 (seen by reference column 3) is 5 % off.
        for y in 0..3 {
            depths[1].values[y * 6 + 1] = 1.05;
        }
        depths[2].values[4] = 0.0;
        depths[2].valid[4] = false;
        depths[2].values[6] = 0.98;
        let opts = FusionOptions { min_views: 1, ..FusionOptions::default() };
        let map = consistency(&cams, &depths, 0, &opts).unwrap();
        #[rustfmt::skip]
        let expected = vec![
            1, 1, 2, 1, 1, 2,
            0, 1, 2, 1, 2, 2,
            1, 1, 2, 1, 2, 2,
        ];
        assert_eq!(map.counts, expected);
        assert_eq!(map.kept(1), 17);
        assert_eq!(map.kept(2), 8);
        // The averaged depth of a pixel consistent in both views is 1.
        assert!((map.fused_depth[5] - 1.0).abs() < 1e-12);
        // Points: with min_views 2, 8 points on the plane z = 1 of the reference.
        let images = vec![Image::zeros(6, 3); 3];
        let mut cloud = PointCloud::default();
        let n = fuse_view(&cams, &depths, &images, 0, &FusionOptions { min_views: 2, average_depth: false, ..opts }, &mut cloud).unwrap();
        assert_eq!(n, 8);
        assert!(cloud.points.iter().all(|p| (p[2] - 1.0).abs() < 1e-6));
        // Pixel (2, 0) → world ((2 − 2.5)/10, (0 − 1)/10, 1).
        assert!((cloud.points[0][0] + 0.05).abs() < 1e-6 && (cloud.points[0][1] + 0.1).abs() < 1e-6);
    }

    #[test]
    fn fusion_refuses_mismatched_inputs() {
        let cams = plane_rig();
        let depths: Vec<DepthMap> = cams.iter().map(plane_depth).collect();
        assert!(consistency(&cams[..2], &depths, 0, &FusionOptions::default()).unwrap_err().to_string().contains("2 cameras, 4 depth maps"));
        let mut small = depths.clone();
        small[1] = DepthMap::empty(8, 8);
        assert!(consistency(&cams, &small, 0, &FusionOptions::default()).unwrap_err().to_string().contains("depth map 1 is 8×8"));
    }
}
