//! CPU ray casting of a scene into an anti-aliased image and an exact depth
//! map, and pair.txt-style view scores.

use crate::scene::Scene;
use ramdepth_data::camera::Camera;
use ramdepth_data::formats::pair::PairEntry;
use ramdepth_data::geometry::{backproject, project, relative_pose, transform_point};
use ramdepth_data::sample::Image;

/// Renders `camera`'s view: colour averaged over `ss × ss` regular
/// sub-pixel samples (aliasing would destroy the matching signal), depth
/// (camera z) from the pixel-centre ray, 0 where the ray hits nothing.
pub fn render(scene: &Scene, camera: &Camera, ss: usize) -> (Image, Vec<f32>) {
    let (w, h) = (camera.width, camera.height);
    let ss = ss.max(1);
    let k_inv = camera.k_inv();
    let origin = camera.centre();
    let mut image = Image::zeros(w, h);
    let mut depth = vec![0f32; w * h];
    let offsets: Vec<f64> = (0..ss).map(|i| (i as f64 + 0.5) / ss as f64 - 0.5).collect();
    let plane = w * h;
    for y in 0..h {
        for x in 0..w {
            let centre = scene.intersect(origin, camera.ray(&k_inv, x as f64, y as f64));
            depth[y * w + x] = centre.map_or(0.0, |hit| hit.t as f32);
            let mut acc = [0.0; 3];
            for dy in &offsets {
                for dx in &offsets {
                    let hit = if ss == 1 { centre } else { scene.intersect(origin, camera.ray(&k_inv, x as f64 + dx, y as f64 + dy)) };
                    // A miss is sky: a pale fixed blue.
                    let c = hit.map_or([0.62, 0.74, 0.9], |hit| scene.shade(&hit));
                    for i in 0..3 {
                        acc[i] += c[i];
                    }
                }
            }
            for (i, a) in acc.iter().enumerate() {
                image.data[i * plane + y * w + x] = (a / (ss * ss) as f64) as f32;
            }
        }
    }
    (image, depth)
}

/// Score of view j for reference i: over a grid of i's pixels with depth,
/// the points also visible in j (in its image and not occluded there),
/// each weighted by exp(−θ²/2σ²), θ the angle between the two viewing rays,
/// σ = 15°. Nearby views with large overlap score highest.
pub fn pair_score(cameras: &[Camera], depths: &[Vec<f32>], i: usize, j: usize) -> f64 {
    let (ci, cj) = (&cameras[i], &cameras[j]);
    let k_inv = ci.k_inv();
    let pose = relative_pose(&ci.e, &cj.e);
    let (oi, oj) = (ci.centre(), cj.centre());
    let sigma = 15f64.to_radians();
    let step = (ci.width.max(ci.height) / 24).max(1);
    let mut score = 0.0;
    for y in (step / 2..ci.height).step_by(step) {
        for x in (step / 2..ci.width).step_by(step) {
            let z = f64::from(depths[i][y * ci.width + x]);
            if z <= 0.0 {
                continue;
            }
            let p_i = backproject(&k_inv, x as f64, y as f64, z);
            let p_j = transform_point(&pose, p_i);
            let Some((u, v)) = project(&cj.k, p_j) else { continue };
            let (ur, vr) = (u.round(), v.round());
            if ur < 0.0 || vr < 0.0 || ur >= cj.width as f64 || vr >= cj.height as f64 {
                continue;
            }
            let zj = f64::from(depths[j][vr as usize * cj.width + ur as usize]);
            if zj <= 0.0 || (zj - p_j[2]).abs() > 0.02 * p_j[2] {
                continue;
            }
            let world = transform_point(&ramdepth_data::geometry::invert_rigid(&ci.e), p_i);
            let (a, b) = (std::array::from_fn::<f64, 3, _>(|k| world[k] - oi[k]), std::array::from_fn::<f64, 3, _>(|k| world[k] - oj[k]));
            let cos = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / ((a.iter().map(|v| v * v).sum::<f64>() * b.iter().map(|v| v * v).sum::<f64>()).sqrt());
            let theta = cos.clamp(-1.0, 1.0).acos();
            score += (-theta * theta / (2.0 * sigma * sigma)).exp();
        }
    }
    score
}

/// pair.txt entries for views `0..n` (ids = indices): every other view with
/// a positive score, best first, at most `max_sources`.
pub fn pair_entries(cameras: &[Camera], depths: &[Vec<f32>], max_sources: usize) -> Vec<PairEntry> {
    let scores: Vec<Vec<f64>> =
        (0..cameras.len()).map(|i| (0..cameras.len()).map(|j| if i == j { 0.0 } else { pair_score(cameras, depths, i, j) }).collect()).collect();
    entries_from_scores(&scores, max_sources)
}

/// Pair entries ranking each view's others by camera distance, nearest
/// first (score 1 / distance).
pub fn pair_entries_by_distance(cameras: &[Camera], max_sources: usize) -> Vec<PairEntry> {
    let centres: Vec<_> = cameras.iter().map(Camera::centre).collect();
    let distance = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    let scores: Vec<Vec<f64>> =
        centres.iter().enumerate().map(|(i, a)| centres.iter().enumerate().map(|(j, b)| if i == j { 0.0 } else { 1.0 / distance(*a, *b) }).collect()).collect();
    entries_from_scores(&scores, max_sources)
}

/// Pair entries listing, for each view, only the views to its right (a
/// positive offset along its camera x axis), nearest first: every source
/// lies on the same side, as on a stereo rig.
pub fn pair_entries_to_the_right(cameras: &[Camera], max_sources: usize) -> Vec<PairEntry> {
    let centres: Vec<_> = cameras.iter().map(Camera::centre).collect();
    let scores: Vec<Vec<f64>> = cameras
        .iter()
        .zip(&centres)
        .map(|(cam, a)| {
            centres
                .iter()
                .map(|b| {
                    let d: [f64; 3] = std::array::from_fn(|k| b[k] - a[k]);
                    let along_x = (0..3).map(|k| cam.e[0][k] * d[k]).sum::<f64>();
                    let distance = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                    if along_x > 1e-9 * (1.0 + distance) {
                        1.0 / distance
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect();
    entries_from_scores(&scores, max_sources)
}

/// Ranks a score matrix into pair entries.
pub fn entries_from_scores(scores: &[Vec<f64>], max_sources: usize) -> Vec<PairEntry> {
    (0..scores.len())
        .map(|i| {
            let mut ranked: Vec<(usize, f64)> = (0..scores.len()).filter(|&j| j != i && scores[i][j] > 0.0).map(|j| (j, scores[i][j])).collect();
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            ranked.truncate(max_sources);
            PairEntry { reference: i, sources: ranked }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Object, OrientedBox, Scene, Shape};
    use crate::texture::Texture;
    use ramdepth_data::camera::{look_at, pinhole};
    use rand::SeedableRng;

    fn wall_scene() -> Scene {
        let tex = Texture::random(&mut ramdepth_data::rng::SeededRng::seed_from_u64(3), 6.0);
        let b = OrientedBox { centre: [0.0, 0.0, 0.0], rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], half: [10.0, 10.0, 10.0] };
        Scene { objects: vec![Object { shape: Shape::Room(b), texture: tex }], light: [0.0, 0.0, 1.0] }
    }

    #[test]
    fn depth_of_a_fronto_parallel_wall_is_its_distance() {
        // Looking along +y at the wall y = 10 from y = 4: depth 6 everywhere
        // the wall is seen (it fills the view).
        let cam = Camera { k: pinhole(32, 24, 60.0, (0.0, 0.0)), e: look_at([0.0, 4.0, 0.0], [0.0, 10.0, 0.0], 0.0), width: 32, height: 24 };
        let (img, depth) = render(&wall_scene(), &cam, 3);
        assert!(depth.iter().all(|d| (d - 6.0).abs() < 1e-5), "{:?}", &depth[..4]);
        assert!(img.data.iter().all(|v| (0.0..=1.0).contains(v)));
        let mean = img.data.iter().sum::<f32>() / img.data.len() as f32;
        let var = img.data.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / img.data.len() as f32;
        assert!(var > 1e-4, "textured, not flat: {var}");
    }

    #[test]
    fn nearer_views_score_higher() {
        let scene = wall_scene();
        let k = pinhole(48, 36, 60.0, (0.0, 0.0));
        let at = |x: f64| Camera { k, e: look_at([x, 4.0, 0.0], [0.0, 10.0, 0.0], 0.0), width: 48, height: 36 };
        let cams = vec![at(0.0), at(0.5), at(3.0)];
        let depths: Vec<Vec<f32>> = cams.iter().map(|c| render(&scene, c, 1).1).collect();
        let entries = pair_entries(&cams, &depths, 10);
        assert_eq!(entries[0].sources[0].0, 1, "{:?}", entries[0]);
        assert!(entries[0].sources[0].1 > entries[0].sources[1].1);
        assert_eq!(entries[2].sources[0].0, 1);
    }
}
