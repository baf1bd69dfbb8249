//! Scene geometry for the synthetic writer: textured oriented boxes (objects,
//! a ground slab) and an inward-facing box (the room), with exact ray
//! casting. Scenes live in "unit" space; the global scale is applied to
//! cameras and depth afterwards (images do not change with scale, which is
//! exactly why depth cannot be read off one image).

use rand::Rng;

use std::sync::Arc;

use crate::texture::{Photo, Texture};

/// Which kind of scene to build.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneKind {
    /// Textured walls all around the cameras with objects of random size
    /// floating at random depths: no ground plane, horizon or size prior to
    /// read depth from.
    Room,
    /// Boxes standing on a ground slab under an empty sky (sky has no depth).
    GroundBoxes,
}

impl SceneKind {
    /// Name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Room => "room",
            SceneKind::GroundBoxes => "ground-boxes",
        }
    }
}

impl std::str::FromStr for SceneKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "room" => Ok(SceneKind::Room),
            "ground-boxes" | "ground_boxes" | "boxes" => Ok(SceneKind::GroundBoxes),
            other => Err(format!("unknown scene kind `{other}`: expected room or ground-boxes")),
        }
    }
}

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn mat_vec(m: &[[f64; 3]; 3], v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

fn mat_t_vec(m: &[[f64; 3]; 3], v: V3) -> V3 {
    [m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2], m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2], m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2]]
}

/// A box with its own axes: rows of `rot` are the box axes in world
/// coordinates (world → box is `rot · (p − centre)`).
#[derive(Clone, Debug, PartialEq)]
pub struct OrientedBox {
    /// Centre.
    pub centre: V3,
    /// Box axes as rows.
    pub rot: [[f64; 3]; 3],
    /// Half extents along the box axes.
    pub half: V3,
}

impl OrientedBox {
    /// Entry and exit distances along a ray and the local axis of each, or
    /// `None` if the ray's line misses the box.
    fn slab(&self, origin: V3, dir: V3) -> Option<((f64, usize), (f64, usize))> {
        let o = mat_vec(&self.rot, sub(origin, self.centre));
        let d = mat_vec(&self.rot, dir);
        let (mut t0, mut t1) = ((f64::NEG_INFINITY, 0), (f64::INFINITY, 0));
        for i in 0..3 {
            if d[i].abs() < 1e-12 {
                if o[i].abs() > self.half[i] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-self.half[i] - o[i]) / d[i], (self.half[i] - o[i]) / d[i]);
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > t0.0 {
                t0 = (near, i);
            }
            if far < t1.0 {
                t1 = (far, i);
            }
        }
        (t0.0 <= t1.0).then_some((t0, t1))
    }

    /// World normal of the face across local axis `axis`, pointing against `dir`.
    fn normal(&self, axis: usize, dir: V3) -> V3 {
        let n = self.rot[axis];
        if dot(n, dir) > 0.0 {
            n.map(|v| -v)
        } else {
            n
        }
    }

    /// Euclidean distance from a point to the box (0 inside).
    pub fn distance(&self, p: V3) -> f64 {
        let q = mat_vec(&self.rot, sub(p, self.centre));
        (0..3).map(|i| (q[i].abs() - self.half[i]).max(0.0).powi(2)).sum::<f64>().sqrt()
    }

    /// World point of local coordinates.
    pub fn to_world(&self, local: V3) -> V3 {
        let w = mat_t_vec(&self.rot, local);
        [w[0] + self.centre[0], w[1] + self.centre[1], w[2] + self.centre[2]]
    }
}

/// How a box is seen.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// From outside (an object, the ground slab).
    Solid(OrientedBox),
    /// From inside (the room's walls).
    Room(OrientedBox),
}

/// A textured shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// Geometry.
    pub shape: Shape,
    /// Appearance.
    pub texture: Texture,
}

/// A ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter.
    pub t: f64,
    /// World point.
    pub point: V3,
    /// Surface normal facing the ray.
    pub normal: V3,
    /// Index of the object.
    pub object: usize,
}

/// A scene in unit space.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Everything that can be hit.
    pub objects: Vec<Object>,
    /// Direction towards the light (unit), for view-independent shading.
    pub light: V3,
}

/// Rays start this far ahead, so a surface is never hit at t = 0.
const EPS: f64 = 1e-9;

impl Scene {
    /// Nearest hit of the ray `origin + t·dir`, t > 0.
    pub fn intersect(&self, origin: V3, dir: V3) -> Option<Hit> {
        let mut best: Option<(f64, usize, usize)> = None;
        for (i, obj) in self.objects.iter().enumerate() {
            let (bx, inside) = match &obj.shape {
                Shape::Solid(b) => (b, false),
                Shape::Room(b) => (b, true),
            };
            let Some(((t0, a0), (t1, a1))) = bx.slab(origin, dir) else { continue };
            let (t, axis) = if inside { (t1, a1) } else { (t0, a0) };
            if t > EPS && best.is_none_or(|b| t < b.0) {
                best = Some((t, i, axis));
            }
        }
        best.map(|(t, i, axis)| {
            let bx = match &self.objects[i].shape {
                Shape::Solid(b) | Shape::Room(b) => b,
            };
            let point = [origin[0] + t * dir[0], origin[1] + t * dir[1], origin[2] + t * dir[2]];
            Hit { t, point, normal: bx.normal(axis, dir), object: i }
        })
    }

    /// Colour of a hit: texture times a view-independent Lambertian term.
    pub fn shade(&self, hit: &Hit) -> [f64; 3] {
        let lambert = 0.55 + 0.45 * dot(hit.normal, self.light).abs();
        self.objects[hit.object].texture.colour(hit.point, hit.normal).map(|c| (c * lambert).clamp(0.0, 1.0))
    }
}

/// A uniformly random rotation (rows orthonormal, det +1).
pub fn random_rotation(rng: &mut impl Rng) -> [[f64; 3]; 3] {
    // Uniform unit quaternion (Shoemake).
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (x, y, z, w) = (a * (tau * u2).sin(), a * (tau * u2).cos(), b * (tau * u3).sin(), b * (tau * u3).cos());
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Rotation about the vertical (z) axis.
pub fn yaw_rotation(angle: f64) -> [[f64; 3]; 3] {
    let (s, c) = angle.sin_cos();
    [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Texture frequency (cycles per unit): features of a few pixels at the
/// cameras' typical distances.
const TEXTURE_FREQUENCY: f64 = 6.0;

/// Share of surfaces that carry a photograph when there are photographs:
/// the rest keep a procedural pattern, whose dense texture keeps the
/// matching signal where a photo is flat.
const PHOTO_SHARE: f64 = 0.75;

/// Typical width of a photograph on a surface, in scene units: a 320-pixel
/// photo then has texels of about an image pixel at the cameras' distances.
const PHOTO_WIDTH: f64 = 2.5;

/// Builds a random scene around `cameras` (centres to keep clear and
/// enclose) with objects gathered near `focus` points (where the cameras look).
/// `ground` fixes the height of a ground-boxes scene's ground (a rig's);
/// otherwise it is drawn below everything. With `photos`, most surfaces
/// carry one of them instead of a procedural pattern (without, the random
/// stream is that of a scene without photos).
pub fn build_scene<R: Rng>(kind: SceneKind, cameras: &[V3], focus: &[V3], ground: Option<f64>, photos: &[Arc<Photo>], rng: &mut R) -> Scene {
    let texture = |rng: &mut R| {
        if !photos.is_empty() && rng.random_bool(PHOTO_SHARE) {
            Texture::photo(rng, photos, PHOTO_WIDTH)
        } else {
            Texture::random(rng, TEXTURE_FREQUENCY)
        }
    };
    let mut objects = Vec::new();
    let all: Vec<V3> = cameras.iter().chain(focus).copied().collect();
    let lo = (0..3).map(|i| all.iter().map(|p| p[i]).fold(f64::INFINITY, f64::min)).collect::<Vec<_>>();
    let hi = (0..3).map(|i| all.iter().map(|p| p[i]).fold(f64::NEG_INFINITY, f64::max)).collect::<Vec<_>>();
    let clear_of_cameras = |b: &OrientedBox| cameras.iter().all(|c| b.distance(*c) > 0.45);
    let ground_z = match kind {
        SceneKind::Room => {
            // Walls 1.5–4.5 units beyond everything, each side on its own.
            let mut half = [0.0; 3];
            let mut centre = [0.0; 3];
            for i in 0..3 {
                let (a, b) = (lo[i] - rng.random_range(1.5..4.5), hi[i] + rng.random_range(1.5..4.5));
                centre[i] = (a + b) / 2.0;
                half[i] = (b - a) / 2.0;
            }
            objects.push(Object { shape: Shape::Room(OrientedBox { centre, rot: yaw_rotation(0.0), half }), texture: texture(rng) });
            None
        }
        SceneKind::GroundBoxes => {
            let drawn = || {
                let z = lo[2].min(focus.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min)) - rng.random_range(0.4..1.2);
                z.min(cameras.iter().map(|c| c[2]).fold(f64::INFINITY, f64::min) - 0.5)
            };
            let z = ground.unwrap_or_else(drawn);
            let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, z - 0.05];
            // A rig looks towards the horizon: its ground reaches further.
            let margin = if ground.is_some() { 15.0 } else { 7.0 };
            let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0 + margin;
            let slab = OrientedBox { centre, rot: yaw_rotation(0.0), half: [extent, extent, 0.05] };
            objects.push(Object { shape: Shape::Solid(slab), texture: texture(rng) });
            Some(z)
        }
    };
    let count = rng.random_range(8..=16);
    let mut attempts = 0;
    while objects.len() < count + 1 && attempts < 400 {
        attempts += 1;
        // Half near what the cameras look at, half anywhere in the space.
        let anchor = if rng.random_bool(0.6) {
            let f = focus[rng.random_range(0..focus.len())];
            let r = 1.8;
            [f[0] + rng.random_range(-r..r), f[1] + rng.random_range(-r..r), f[2] + rng.random_range(-r..r)]
        } else {
            std::array::from_fn(|i| rng.random_range(lo[i] - 1.0..hi[i] + 1.0))
        };
        let b = match ground_z {
            None => OrientedBox { centre: anchor, rot: random_rotation(rng), half: std::array::from_fn(|_| rng.random_range(0.08..0.8)) },
            Some(z) => {
                let half = [rng.random_range(0.15..0.8), rng.random_range(0.15..0.8), rng.random_range(0.1..0.9)];
                OrientedBox { centre: [anchor[0], anchor[1], z + half[2]], rot: yaw_rotation(rng.random_range(0.0..std::f64::consts::PI)), half }
            }
        };
        if clear_of_cameras(&b) {
            objects.push(Object { shape: Shape::Solid(b), texture: texture(rng) });
        }
    }
    let l = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(0.3..1.0)];
    let n = dot(l, l).sqrt();
    Scene { objects, light: l.map(|v| v / n) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn unit_box() -> OrientedBox {
        OrientedBox { centre: [0.0, 0.0, 5.0], rot: yaw_rotation(0.3), half: [1.0, 1.0, 1.0] }
    }

    #[test]
    fn solid_box_hit_from_outside_room_from_inside() {
        let tex = Texture::random(&mut ramdepth_data::rng::SeededRng::seed_from_u64(0), 4.0);
        let solid = Scene { objects: vec![Object { shape: Shape::Solid(unit_box()), texture: tex.clone() }], light: [0.0, 0.0, 1.0] };
        let hit = solid.intersect([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]).unwrap();
        assert!((hit.t - 4.0).abs() < 1e-12 && hit.normal == [0.0, 0.0, -1.0]);
        assert!(solid.intersect([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]).is_none());
        let room = Scene { objects: vec![Object { shape: Shape::Room(unit_box()), texture: tex }], light: [0.0, 0.0, 1.0] };
        let hit = room.intersect([0.0, 0.0, 5.0], [0.0, 0.0, 1.0]).unwrap();
        assert!((hit.t - 1.0).abs() < 1e-12 && hit.normal == [0.0, 0.0, -1.0], "{hit:?}");
    }

    #[test]
    fn rotations_are_orthonormal() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(4);
        for _ in 0..20 {
            let r = random_rotation(&mut rng);
            for i in 0..3 {
                for j in 0..3 {
                    let d = dot(r[i], r[j]);
                    assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn scenes_keep_cameras_clear_and_enclosed() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(8);
        let cams = [[0.0, -3.0, 0.5], [1.0, -3.0, 0.8], [-1.0, -2.5, 0.2]];
        for kind in [SceneKind::Room, SceneKind::GroundBoxes] {
            let s = build_scene(kind, &cams, &[[0.0, 0.0, 0.0]], None, &[], &mut rng);
            assert!(s.objects.len() >= 8, "{kind:?}: {} objects", s.objects.len());
            for o in &s.objects[1..] {
                let Shape::Solid(b) = &o.shape else { panic!("objects are solid") };
                assert!(cams.iter().all(|c| b.distance(*c) > 0.45));
            }
            // Every camera sees something straight ahead in a room.
            if kind == SceneKind::Room {
                assert!(cams.iter().all(|c| s.intersect(*c, [0.3, 1.0, 0.1]).is_some()));
            }
        }
    }
}
