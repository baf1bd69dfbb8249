//! Source-view selection by pose overlap, for posed photos without a
//! pair.txt (in the spirit of MVSNet's view selection).
//!
//! A grid of reference pixels is back-projected onto the fronto-parallel
//! plane at a representative depth (the median depth of the sparse points
//! the reference sees, or one derived from the camera centres) and projected
//! into each candidate. The score is the mean over the grid of
//! "inside the candidate" × g(θ), θ the angle between the two viewing rays of
//! the point: g = 1 for θ in [5°, 15°], a narrow Gaussian below (a zero
//! baseline gives no depth signal) and a wide one above (large angles change
//! appearance too much to match). Pure f64 geometry on the host.

use crate::camera::Camera;
use crate::geometry::{backproject, invert3, invert_rigid, project, transform_point};

type V3 = [f64; 3];

/// Parameters of the score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewSelectionOptions {
    /// Reference pixels sampled per axis.
    pub grid: usize,
    /// Smallest preferred ray angle, degrees.
    pub angle_low_deg: f64,
    /// Largest preferred ray angle, degrees.
    pub angle_high_deg: f64,
    /// Width of the penalty below `angle_low_deg`, degrees.
    pub sigma_low_deg: f64,
    /// Width of the penalty above `angle_high_deg`, degrees.
    pub sigma_high_deg: f64,
}

impl Default for ViewSelectionOptions {
    /// 20×20 samples; prefer 5–15°; θ = 0 weighs e^(−25/8) ≈ 0.04, θ = 45° e^(−4.5) ≈ 0.01.
    fn default() -> Self {
        Self { grid: 20, angle_low_deg: 5.0, angle_high_deg: 15.0, sigma_low_deg: 2.0, sigma_high_deg: 10.0 }
    }
}

/// One candidate source of a reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SourceCandidate {
    /// Index of the view among the cameras given.
    pub index: usize,
    /// The score: mean over the grid of inside × g(θ), in [0, 1].
    pub score: f64,
    /// Fraction of the grid landing inside the candidate image.
    pub overlap: f64,
    /// Mean ray angle of the points inside, degrees (0 if none).
    pub angle_deg: f64,
}

/// g(θ) of the module notes.
pub fn angle_weight(theta_deg: f64, options: &ViewSelectionOptions) -> f64 {
    let gauss = |d: f64, s: f64| (-(d * d) / (2.0 * s * s)).exp();
    if theta_deg < options.angle_low_deg {
        gauss(theta_deg - options.angle_low_deg, options.sigma_low_deg)
    } else if theta_deg > options.angle_high_deg {
        gauss(theta_deg - options.angle_high_deg, options.sigma_high_deg)
    } else {
        1.0
    }
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

fn inside(u: f64, v: f64, width: usize, height: usize) -> bool {
    u >= -0.5 && v >= -0.5 && u < width as f64 - 0.5 && v < height as f64 - 0.5
}

/// Median depth of the world points in front of `camera` that project into
/// its image; `None` if there is none.
pub fn median_point_depth(camera: &Camera, points: &[V3]) -> Option<f64> {
    let depths = points
        .iter()
        .filter_map(|p| {
            let c = transform_point(&camera.e, *p);
            let (u, v) = project(&camera.k, c)?;
            inside(u, v, camera.width, camera.height).then_some(c[2])
        })
        .collect();
    median(depths)
}

/// A depth from the camera centres alone: the median depth, along the
/// reference's optical axis, of the closest approach of its axis to every
/// other camera's axis in front of both; for (near-)parallel axes, the
/// median baseline / tan 10° (the depth at which that baseline gives a 10°
/// ray angle). `None` with no other camera at a distinct centre.
pub fn depth_from_centres(cameras: &[Camera], reference: usize) -> Option<f64> {
    let r = &cameras[reference];
    let (c0, a0) = (r.centre(), [r.e[2][0], r.e[2][1], r.e[2][2]]);
    let mut crossings = Vec::new();
    let mut baselines = Vec::new();
    for (j, cam) in cameras.iter().enumerate() {
        if j == reference {
            continue;
        }
        let (cj, aj) = (cam.centre(), [cam.e[2][0], cam.e[2][1], cam.e[2][2]]);
        let w = sub(c0, cj);
        let baseline = dot(w, w).sqrt();
        if baseline > 0.0 {
            baselines.push(baseline);
        }
        // Closest points c0 + s·a0 and cj + t·aj of the two axes (unit directions).
        let b = dot(a0, aj);
        let denom = 1.0 - b * b;
        if denom < 1e-6 || baseline == 0.0 {
            continue;
        }
        let (d, e) = (dot(a0, w), dot(aj, w));
        let s = (b * e - d) / denom;
        let t = (e - b * d) / denom;
        if s > 0.0 && t > 0.0 {
            crossings.push(s);
        }
    }
    median(crossings).or_else(|| median(baselines).map(|b| b / 10f64.to_radians().tan()))
}

/// The depth to score candidates at: [`median_point_depth`] of `points`
/// when it has any, else [`depth_from_centres`].
pub fn representative_depth(cameras: &[Camera], reference: usize, points: &[V3]) -> Option<f64> {
    median_point_depth(&cameras[reference], points).or_else(|| depth_from_centres(cameras, reference))
}

/// Scores one candidate for `reference` at `depth`.
pub fn score_source(cameras: &[Camera], reference: usize, candidate: usize, depth: f64, options: &ViewSelectionOptions) -> SourceCandidate {
    let (r, c) = (&cameras[reference], &cameras[candidate]);
    let Some(k_inv) = invert3(&r.k) else { return SourceCandidate { index: candidate, score: 0.0, overlap: 0.0, angle_deg: 0.0 } };
    let to_world = invert_rigid(&r.e);
    let (o_r, o_c) = (r.centre(), c.centre());
    let g = options.grid.max(1);
    let (mut weight, mut hits, mut angle) = (0.0, 0usize, 0.0);
    for gy in 0..g {
        for gx in 0..g {
            let u = (gx as f64 + 0.5) * r.width as f64 / g as f64 - 0.5;
            let v = (gy as f64 + 0.5) * r.height as f64 / g as f64 - 0.5;
            let world = transform_point(&to_world, backproject(&k_inv, u, v, depth));
            let Some((x, y)) = project(&c.k, transform_point(&c.e, world)) else { continue };
            if !inside(x, y, c.width, c.height) {
                continue;
            }
            let (a, b) = (sub(world, o_r), sub(world, o_c));
            let cos = dot(a, b) / (dot(a, a) * dot(b, b)).sqrt();
            let theta = cos.clamp(-1.0, 1.0).acos().to_degrees();
            hits += 1;
            angle += theta;
            weight += angle_weight(theta, options);
        }
    }
    let n = (g * g) as f64;
    SourceCandidate { index: candidate, score: weight / n, overlap: hits as f64 / n, angle_deg: if hits > 0 { angle / hits as f64 } else { 0.0 } }
}

/// Every other view with a positive score for `reference`, best first (ties
/// by index); empty when no view overlaps, which callers report as "no
/// usable source".
pub fn select_sources(cameras: &[Camera], reference: usize, depth: f64, options: &ViewSelectionOptions) -> Vec<SourceCandidate> {
    let mut out: Vec<SourceCandidate> =
        (0..cameras.len()).filter(|&j| j != reference).map(|j| score_source(cameras, reference, j, depth, options)).filter(|s| s.score > 0.0).collect();
    out.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.index.cmp(&b.index)));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{look_at, pinhole};
    use crate::geometry::IDENTITY4;

    fn cam_at(centre: V3, target: V3) -> Camera {
        Camera { k: pinhole(64, 48, 60.0, (0.0, 0.0)), e: look_at(centre, target, 0.0), width: 64, height: 48 }
    }

    /// Cameras around a target 5 units in front of the reference, at `deg` of
    /// ray angle at the target.
    fn around(deg: f64) -> Camera {
        let a = deg.to_radians();
        cam_at([5.0 * a.sin(), 5.0 - 5.0 * a.cos(), 1.0], [0.0, 5.0, 1.0])
    }

    #[test]
    fn a_camera_looking_away_scores_zero_and_is_not_listed() {
        let reference = cam_at([0.0, 0.0, 1.0], [0.0, 5.0, 1.0]);
        let away = cam_at([0.2, 0.0, 1.0], [0.2, -5.0, 1.0]);
        let s = score_source(&[reference.clone(), away.clone()], 0, 1, 5.0, &ViewSelectionOptions::default());
        assert_eq!((s.score, s.overlap), (0.0, 0.0));
        assert!(select_sources(&[reference, away], 0, 5.0, &ViewSelectionOptions::default()).is_empty());
    }

    #[test]
    fn zero_baseline_is_not_preferred_over_a_moderate_baseline_nor_is_a_large_angle() {
        let reference = cam_at([0.0, 0.0, 1.0], [0.0, 5.0, 1.0]);
        let cams = vec![reference.clone(), reference.clone(), around(10.0), around(60.0), around(3.0)];
        let opts = ViewSelectionOptions::default();
        let ranked = select_sources(&cams, 0, 5.0, &opts);
        let order: Vec<usize> = ranked.iter().map(|s| s.index).collect();
        assert_eq!(order[0], 2, "{ranked:?}");
        let score = |i: usize| ranked.iter().find(|s| s.index == i).map_or(0.0, |s| s.score);
        assert!(score(2) > 3.0 * score(1), "{ranked:?}");
        assert!(score(2) > score(3) && score(4) > score(1), "{ranked:?}");
        // The identical camera overlaps fully at zero angle.
        let same = ranked.iter().find(|s| s.index == 1).unwrap();
        assert!((same.overlap - 1.0).abs() < 1e-12 && same.angle_deg < 1e-6);
        assert!((same.score - angle_weight(0.0, &opts)).abs() < 1e-12);
        // The 10° camera: angles at the grid points are near 10°.
        let ten = &ranked[0];
        assert!((ten.angle_deg - 10.0).abs() < 2.0, "{ten:?}");
    }

    #[test]
    fn candidates_are_sorted_best_first_with_ties_by_index() {
        let reference = cam_at([0.0, 0.0, 1.0], [0.0, 5.0, 1.0]);
        let cams = vec![around(40.0), around(8.0), reference.clone(), around(8.0), around(25.0), reference];
        let ranked = select_sources(&cams, 2, 5.0, &ViewSelectionOptions::default());
        for w in ranked.windows(2) {
            assert!(w[0].score >= w[1].score);
            if w[0].score == w[1].score {
                assert!(w[0].index < w[1].index);
            }
        }
        assert_eq!((ranked[0].index, ranked[1].index), (1, 3));
        assert!(ranked.iter().all(|s| s.index != 2));
    }

    #[test]
    fn angle_weight_is_flat_inside_the_band_and_falls_outside() {
        let o = ViewSelectionOptions::default();
        assert_eq!(angle_weight(5.0, &o), 1.0);
        assert_eq!(angle_weight(15.0, &o), 1.0);
        assert!((angle_weight(0.0, &o) - (-25.0f64 / 8.0).exp()).abs() < 1e-12);
        assert!((angle_weight(25.0, &o) - (-0.5f64).exp()).abs() < 1e-12);
    }

    #[test]
    fn representative_depth_from_points_or_from_converging_axes() {
        let reference = Camera { k: pinhole(64, 48, 60.0, (0.0, 0.0)), e: IDENTITY4, width: 64, height: 48 };
        // Depths 2, 3, 4 in view; one behind, one outside the image.
        let pts = [[0.0, 0.0, 2.0], [0.1, 0.1, 3.0], [-0.2, 0.0, 4.0], [0.0, 0.0, -3.0], [50.0, 0.0, 1.0]];
        assert_eq!(median_point_depth(&reference, &pts), Some(3.0));
        assert_eq!(median_point_depth(&reference, &pts[3..]), None);
        // Axes converging 5 units in front of the reference.
        let r = cam_at([0.0, 0.0, 1.0], [0.0, 5.0, 1.0]);
        let cams = vec![r, around(12.0), around(20.0)];
        let d = depth_from_centres(&cams, 0).unwrap();
        assert!((d - 5.0).abs() < 1e-9, "{d}");
        assert_eq!(representative_depth(&cams, 0, &[]), Some(d));
        // Parallel axes (a stereo pair, baseline 0.5): baseline / tan 10°.
        let right = Camera {
            e: {
                let mut e = IDENTITY4;
                e[0][3] = -0.5;
                e
            },
            ..reference.clone()
        };
        let d = depth_from_centres(&[reference.clone(), right], 0).unwrap();
        assert!((d - 0.5 / 10f64.to_radians().tan()).abs() < 1e-12);
        assert_eq!(depth_from_centres(&[reference.clone(), reference], 0), None);
    }
}
