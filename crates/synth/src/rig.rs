//! The rigs of each dataset, placing [`Camera`]s: a cluster of views
//! looking at one region (BlendedMVS), DTU's fixed arm positions shared by
//! every scan, and smooth forward-moving trajectories (TartanAir,
//! UnrealStereo4K).

use rand::Rng;

use ramdepth_data::camera::{look_at, pinhole, Camera};
use ramdepth_data::geometry::{cross, normalise, Mat3};

type V3 = [f64; 3];

fn random_unit_in_cone(axis: V3, max_angle: f64, rng: &mut impl Rng) -> V3 {
    // A random direction within `max_angle` of `axis`.
    let helper = if axis[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
    let u = normalise(cross(axis, helper));
    let w = cross(axis, u);
    let cos_max = max_angle.cos();
    let ct = rng.random_range(cos_max..1.0);
    let st = (1.0 - ct * ct).sqrt();
    let phi = rng.random_range(0.0..std::f64::consts::TAU);
    normalise(std::array::from_fn(|i| ct * axis[i] + st * (phi.cos() * u[i] + phi.sin() * w[i])))
}

/// A cluster of views at random positions and distances looking at a common
/// region; returns the cameras and the region's centre.
/// `above_ground` keeps the views between 10° and 60° of elevation.
pub fn orbit_cluster(views: usize, width: usize, height: usize, above_ground: bool, spread: f64, rng: &mut impl Rng) -> (Vec<Camera>, V3) {
    let target = [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)];
    let elevation_range: std::ops::Range<f64> = if above_ground { 0.3..0.8 } else { -0.5..0.5 };
    let (az, el) = (rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(elevation_range));
    let base = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
    let distance = rng.random_range(1.8..4.0);
    let hfov = rng.random_range(50.0..70.0);
    let k = pinhole(width, height, hfov, (rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)));
    let cameras = (0..views)
        .map(|_| {
            let mut dir = random_unit_in_cone(base, spread, rng);
            if above_ground {
                dir[2] = dir[2].clamp(0.17, 0.87);
                dir = normalise(dir);
            }
            // Radial jitter shrinks with the cone so that narrow clusters
            // move sideways (stereo-like) rather than along the view axis.
            let r = spread / 0.55;
            let d = distance * rng.random_range(1.0 - 0.25 * r..1.0 + 0.35 * r);
            let centre = std::array::from_fn(|i| target[i] + d * dir[i]);
            let aim = std::array::from_fn(|i| target[i] + rng.random_range(-0.15..0.15) * d);
            Camera { k, e: look_at(centre, aim, rng.random_range(-0.15..0.15)), width, height }
        })
        .collect();
    (cameras, target)
}

/// How the views of a BlendedMVS-like (or COLMAP) scene are placed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Rig {
    /// At random in a cone around a common target, at random distances:
    /// depth relative to the baseline differs from pair to pair, so only
    /// matching tells the pose-normalised scale.
    #[default]
    Orbit,
    /// A camera at one height above the ground with one pitch and field of
    /// view per scene, its views on a small horizontal ring (a hexagon for
    /// 6) with a common heading: a camera on a mast. The nearest views are
    /// all one ring side away, so depth relative to the baseline is the same
    /// function of the image in every scene (read off the horizon and the
    /// ground), and matching refines it.
    GroundRing,
    /// The mast camera of [`Rig::GroundRing`] moved sideways along a
    /// straight track, its views [`TRACK_STEP`] apart with a common
    /// heading: a strafing pass. Each view's sources are the views to its
    /// right, nearest first, so that in every sample depth grows in the same
    /// direction along the epipolar line (leftwards in the sources), as on
    /// a stereo rig; the last views, with fewer than two on their right,
    /// serve only as sources.
    GroundTrack,
    /// The mast camera of [`Rig::GroundRing`] at random points of a ball
    /// of radius [`CLOUD_RADIUS`] around the mast's top, with a common
    /// heading: general camera motion. Each view's sources are its nearest
    /// views, which lie on every side of it, with baselines sideways,
    /// forwards and up or down; only the pose tells in which direction
    /// along the epipolar line depth grows.
    GroundCloud,
}

impl Rig {
    /// Whether the rig stands on a ground plane (needs ground-boxes scenes).
    pub fn needs_ground(self) -> bool {
        matches!(self, Rig::GroundRing | Rig::GroundTrack | Rig::GroundCloud)
    }
}

impl std::str::FromStr for Rig {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "orbit" => Ok(Rig::Orbit),
            "ground-ring" | "ground_ring" => Ok(Rig::GroundRing),
            "ground-track" | "ground_track" => Ok(Rig::GroundTrack),
            "ground-cloud" | "ground_cloud" => Ok(Rig::GroundCloud),
            other => Err(format!("unknown rig `{other}`: expected orbit, ground-ring, ground-track or ground-cloud")),
        }
    }
}

/// The cameras of one scene, the points they look at and, for a ground
/// rig, the height of the ground the scene must stand on.
pub struct Cluster {
    /// The views' cameras.
    pub cameras: Vec<Camera>,
    /// Where they look (objects gather there).
    pub focus: Vec<V3>,
    /// Height of the ground plane, if the rig fixes it.
    pub ground: Option<f64>,
}

/// Camera height above the ground of [`Rig::GroundRing`] (scene units).
pub const RING_HEIGHT: f64 = 1.0;
/// Distance between neighbouring views of [`Rig::GroundRing`] (the side
/// of the ring's polygon).
pub const RING_SIDE: f64 = 0.25;
/// Distance between neighbouring views of [`Rig::GroundTrack`].
pub const TRACK_STEP: f64 = 0.25;
/// Radius of the ball the views of [`Rig::GroundCloud`] lie in.
pub const CLOUD_RADIUS: f64 = 0.3;
/// Least distance between two views of [`Rig::GroundCloud`]: no pair
/// without a baseline.
pub const CLOUD_MIN_BASELINE: f64 = 0.1;

/// Views of one scene on `rig`.
pub fn cluster(rig: Rig, views: usize, width: usize, height: usize, above_ground: bool, spread: f64, rng: &mut impl Rng) -> Cluster {
    match rig {
        Rig::Orbit => {
            let (cameras, target) = orbit_cluster(views, width, height, above_ground, spread, rng);
            Cluster { cameras, focus: vec![target], ground: None }
        }
        Rig::GroundRing => ground_ring(views, width, height, rng),
        Rig::GroundTrack => ground_track(views, width, height, rng),
        Rig::GroundCloud => ground_cloud(views, width, height, rng),
    }
}

/// [`Rig::GroundCloud`]: the ground is the plane z = 0.
fn ground_cloud(views: usize, width: usize, height: usize, rng: &mut impl Rng) -> Cluster {
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let pitch: f64 = rng.random_range(0.22..0.30);
    let k = pinhole(width, height, 60.0, (0.0, 0.0));
    let mut centres: Vec<V3> = Vec::with_capacity(views);
    // Uniform in the ball, by rejection; a point too near an earlier view
    // is drawn again (a bounded number of times: the ball holds dozens).
    for _ in 0..views {
        let mut centre = [0.0, 0.0, RING_HEIGHT];
        for _ in 0..1000 {
            let p: V3 = std::array::from_fn(|_| rng.random_range(-CLOUD_RADIUS..CLOUD_RADIUS));
            let inside = p.iter().map(|v| v * v).sum::<f64>() <= CLOUD_RADIUS * CLOUD_RADIUS;
            let c = [p[0], p[1], RING_HEIGHT + p[2]];
            let apart = centres.iter().all(|q| (0..3).map(|j| (q[j] - c[j]).powi(2)).sum::<f64>() >= CLOUD_MIN_BASELINE * CLOUD_MIN_BASELINE);
            centre = c;
            if inside && apart {
                break;
            }
        }
        centres.push(centre);
    }
    let cameras = centres
        .into_iter()
        .map(|c| {
            let (y, p): (f64, f64) = (yaw + rng.random_range(-0.02..0.02), pitch + rng.random_range(-0.01..0.01));
            mast_camera(c, y, p, k, width, height)
        })
        .collect();
    let ahead = |d: f64| [d * yaw.cos(), d * yaw.sin(), 0.0];
    Cluster { cameras, focus: vec![ahead(2.5), ahead(5.0)], ground: Some(0.0) }
}

/// Heading (yaw) and pitch of a mast camera, a per-view jitter added by the
/// caller, as a hand on the mast.
fn mast_camera(centre: V3, yaw: f64, pitch: f64, k: Mat3, width: usize, height: usize) -> Camera {
    let dir = [yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), -pitch.sin()];
    Camera { k, e: look_at(centre, std::array::from_fn(|j| centre[j] + dir[j]), 0.0), width, height }
}

/// [`Rig::GroundTrack`]: the ground is the plane z = 0.
fn ground_track(views: usize, width: usize, height: usize, rng: &mut impl Rng) -> Cluster {
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let pitch: f64 = rng.random_range(0.22..0.30);
    let k = pinhole(width, height, 60.0, (0.0, 0.0));
    // The camera's right is (sin yaw, −cos yaw, 0); the track is centred on the origin.
    let right = [yaw.sin(), -yaw.cos(), 0.0];
    let cameras = (0..views)
        .map(|i| {
            let offset = TRACK_STEP * (i as f64 - (views as f64 - 1.0) / 2.0);
            let centre = [offset * right[0], offset * right[1], RING_HEIGHT];
            let (y, p) = (yaw + rng.random_range(-0.01..0.01), pitch + rng.random_range(-0.005..0.005));
            mast_camera(centre, y, p, k, width, height)
        })
        .collect();
    let ahead = |d: f64| [d * yaw.cos(), d * yaw.sin(), 0.0];
    Cluster { cameras, focus: vec![ahead(2.5), ahead(5.0)], ground: Some(0.0) }
}

/// [`Rig::GroundRing`]: the ground is the plane z = 0.
fn ground_ring(views: usize, width: usize, height: usize, rng: &mut impl Rng) -> Cluster {
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let pitch: f64 = rng.random_range(0.22..0.30);
    let k = pinhole(width, height, 60.0, (0.0, 0.0));
    // A regular polygon with side RING_SIDE (two views: a pair RING_SIDE apart).
    let radius = if views < 3 { RING_SIDE / 2.0 } else { RING_SIDE / (2.0 * (std::f64::consts::PI / views as f64).sin()) };
    let phase = rng.random_range(0.0..std::f64::consts::TAU);
    let cameras = (0..views)
        .map(|i| {
            let a = phase + std::f64::consts::TAU * i as f64 / views as f64;
            let centre = [radius * a.cos(), radius * a.sin(), RING_HEIGHT];
            // Small per-view jitter of heading and pitch, as a hand on the mast.
            let (y, p): (f64, f64) = (yaw + rng.random_range(-0.02..0.02), pitch + rng.random_range(-0.01..0.01));
            mast_camera(centre, y, p, k, width, height)
        })
        .collect();
    let ahead = |d: f64| [d * yaw.cos(), d * yaw.sin(), 0.0];
    Cluster { cameras, focus: vec![ahead(2.5), ahead(5.0)], ground: Some(0.0) }
}

/// DTU-like fixed rig: views on arcs of a sphere of radius 4 around the
/// origin, rows of rising elevation, all looking at the origin.
pub fn dtu_rig(views: usize, width: usize, height: usize) -> Vec<Camera> {
    let rows = views.div_ceil(7).clamp(1, 5);
    let per_row = views.div_ceil(rows);
    let k = pinhole(width, height, 38.0, (0.0, 0.0));
    (0..views)
        .map(|i| {
            let (row, col) = (i / per_row, i % per_row);
            let el = (20.0 + 12.0 * row as f64).to_radians();
            // Serpentine order, as the arm sweeps: neighbours in index are
            // neighbours in space.
            let c = if row % 2 == 0 { col } else { per_row - 1 - col };
            let az = (-35.0 + 70.0 * c as f64 / (per_row.max(2) - 1) as f64).to_radians() - std::f64::consts::FRAC_PI_2;
            let centre = [4.0 * el.cos() * az.cos(), 4.0 * el.cos() * az.sin(), 4.0 * el.sin()];
            Camera { k, e: look_at(centre, [0.0, 0.0, 0.0], 0.0), width, height }
        })
        .collect()
}

/// A smooth forward-moving trajectory with a 90° horizontal field of view
/// (TartanAir's and UnrealStereo4K's camera: fx = fy = w/2, cx = w/2,
/// cy = h/2); returns the cameras and points ahead of them.
pub fn trajectory(frames: usize, width: usize, height: usize, rng: &mut impl Rng) -> (Vec<Camera>, Vec<V3>) {
    let k = [[width as f64 / 2.0, 0.0, width as f64 / 2.0], [0.0, width as f64 / 2.0, height as f64 / 2.0], [0.0, 0.0, 1.0]];
    let mut yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let yaw_rate = rng.random_range(-0.05..0.05);
    let step = rng.random_range(0.06..0.16);
    let phase = rng.random_range(0.0..std::f64::consts::TAU);
    let mut pos = [0.0, 0.0, 0.0];
    let mut cameras = Vec::with_capacity(frames);
    let mut ahead = Vec::with_capacity(frames);
    for f in 0..frames {
        let pitch = 0.08 * (phase + 0.4 * f as f64).sin();
        let dir = [pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin()];
        let look = std::array::from_fn(|i| pos[i] + dir[i]);
        cameras.push(Camera { k, e: look_at(pos, look, 0.03 * (phase + 0.7 * f as f64).cos()), width, height });
        ahead.push(std::array::from_fn(|i| pos[i] + 2.5 * dir[i]));
        for i in 0..2 {
            pos[i] += step * [yaw.cos(), yaw.sin()][i];
        }
        pos[2] += rng.random_range(-0.01..0.01);
        yaw += yaw_rate + rng.random_range(-0.01..0.01);
    }
    (cameras, ahead)
}

/// The right camera of a rectified stereo pair: the centre moved by
/// `baseline` along the left camera's x axis (so t₁ₓ = t₀ₓ − baseline).
pub fn stereo_partner(left: &Camera, baseline: f64) -> Camera {
    let mut e = left.e;
    e[0][3] -= baseline;
    Camera { e, ..left.clone() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ramdepth_data::geometry::{project, transform_point};
    use rand::SeedableRng;

    /// The cloud rig's nearest neighbours lie on every side of a view, in
    /// its own camera frame: left and right, above and below, in front and
    /// behind, and never closer than the least baseline.
    #[test]
    fn the_cloud_rig_has_sources_on_every_side() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(11);
        let mut signs = [[false; 2]; 3];
        for _ in 0..4 {
            let Cluster { cameras, ground, .. } = cluster(Rig::GroundCloud, 8, 160, 120, true, 0.55, &mut rng);
            assert_eq!(ground, Some(0.0));
            for (i, c) in cameras.iter().enumerate() {
                let mut others: Vec<(f64, [f64; 3])> = cameras
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, o)| {
                        let p = transform_point(&c.e, o.centre());
                        (p.iter().map(|v| v * v).sum::<f64>().sqrt(), p)
                    })
                    .collect();
                others.sort_by(|a, b| a.0.total_cmp(&b.0));
                assert!(others[0].0 >= CLOUD_MIN_BASELINE - 1e-9, "views {} apart", others[0].0);
                for (_, p) in &others[..3] {
                    for axis in 0..3 {
                        signs[axis][(p[axis] > 0.0) as usize] = true;
                    }
                }
            }
        }
        assert_eq!(signs, [[true; 2]; 3], "sources on one side only along some axis");
    }

    #[test]
    fn stereo_partner_is_to_the_right_with_baseline_in_tx() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(2);
        let (cams, _) = trajectory(3, 64, 48, &mut rng);
        let right = stereo_partner(&cams[1], 0.3);
        let (cl, cr) = (cams[1].centre(), right.centre());
        let moved = transform_point(&cams[1].e, cr);
        assert!((moved[0] - 0.3).abs() < 1e-12 && moved[1].abs() < 1e-12 && moved[2].abs() < 1e-12, "{moved:?} {cl:?}");
        assert!((ramdepth_data::formats::unreal::baseline(&cams[1].e, &right.e) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn rigs_look_at_their_region() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(5);
        let (cams, target) = orbit_cluster(6, 160, 128, false, 0.55, &mut rng);
        for c in &cams {
            let (u, v) = project(&c.k, transform_point(&c.e, target)).unwrap();
            assert!((0.0..160.0).contains(&u) && (0.0..128.0).contains(&v));
        }
        for c in dtu_rig(10, 160, 128) {
            let (u, v) = project(&c.k, transform_point(&c.e, [0.0, 0.0, 0.0])).unwrap();
            assert!((u - 80.0).abs() < 1e-9 && (v - 64.0).abs() < 1e-9);
        }
    }

    #[test]
    fn ground_ring_views_share_height_heading_and_neighbour_distance() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(9);
        let Cluster { cameras, focus, ground } = cluster(Rig::GroundRing, 6, 160, 120, true, 0.55, &mut rng);
        assert_eq!(ground, Some(0.0));
        let centres: Vec<V3> = cameras.iter().map(Camera::centre).collect();
        let distance = |a: V3, b: V3| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
        for (i, c) in centres.iter().enumerate() {
            assert!((c[2] - RING_HEIGHT).abs() < 1e-12, "view {i} at height {}", c[2]);
            let mut d: Vec<f64> = centres.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, o)| distance(*c, *o)).collect();
            d.sort_by(f64::total_cmp);
            // The two nearest views sit one ring side away: every
            // reference has the same pose-normalisation scale.
            assert!((d[0] - RING_SIDE).abs() < 1e-12 && (d[1] - RING_SIDE).abs() < 1e-12, "view {i}: {d:?}");
            assert!(d[2] > 1.5 * RING_SIDE);
        }
        for cam in &cameras {
            // The ground ahead is below the image centre, the focus points in view.
            let optical_axis = cam.e[2];
            assert!(optical_axis[2] < -0.2 && optical_axis[2] > -0.31, "pitch {}", optical_axis[2]);
            for f in &focus {
                let (u, v) = project(&cam.k, transform_point(&cam.e, *f)).unwrap();
                assert!((0.0..160.0).contains(&u) && (0.0..120.0).contains(&v), "focus at ({u}, {v})");
            }
        }
    }
}
