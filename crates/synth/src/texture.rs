//! Surface textures. Procedural solid textures give colour as a function
//! of the 3D surface point, so every view sees the same pattern without any
//! UV mapping; they are high-frequency and coloured so photometric matching
//! has signal everywhere. Photo textures map a photograph onto each face by
//! the plane the face lies in, so the scenes also carry the statistics of
//! real images (edges, smooth gradients, flat regions, sensor noise).

use std::path::Path;
use std::sync::Arc;

use ramdepth_data::error::{DataError, Result};
use ramdepth_data::sample::Image;
use rand::Rng;

/// Integer lattice hash → [0, 1).
fn hash(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let mut h = seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h = h.rotate_left(31) ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h = (h ^ (h >> 33)).wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h = (h ^ (h >> 33)).wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise in [0, 1) with smoothstep interpolation.
fn value_noise(p: [f64; 3], seed: u64) -> f64 {
    let i = p.map(|v| v.floor());
    let f = [p[0] - i[0], p[1] - i[1], p[2] - i[2]].map(|t| t * t * (3.0 - 2.0 * t));
    let (x, y, z) = (i[0] as i64, i[1] as i64, i[2] as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { f[0] } else { 1.0 - f[0] }) * (if dy == 1 { f[1] } else { 1.0 - f[1] }) * (if dz == 1 { f[2] } else { 1.0 - f[2] });
                acc += w * hash(x + dx, y + dy, z + dz, seed);
            }
        }
    }
    acc
}

/// Multi-octave value noise (fBm) in [0, 1).
fn fbm(p: [f64; 3], octaves: u32, seed: u64) -> f64 {
    let (mut sum, mut amp, mut norm, mut freq) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(p.map(|v| v * freq), seed.wrapping_add(u64::from(o) * 7919));
        norm += amp;
        amp *= 0.6;
        freq *= 2.03;
    }
    sum / norm
}

/// A photograph to map onto faces: planar RGB in [0, 1].
#[derive(Clone, PartialEq)]
pub struct Photo {
    /// File it was read from (for messages).
    pub name: String,
    image: Image,
}

impl std::fmt::Debug for Photo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Photo({}, {}×{})", self.name, self.image.width, self.image.height)
    }
}

impl Photo {
    /// Wraps a decoded image.
    pub fn new(name: impl Into<String>, image: Image) -> Self {
        Self { name: name.into(), image }
    }

    /// Bilinear colour at (u, v) in photo widths, mirrored beyond the
    /// edges so that a face larger than the photo shows no seam.
    fn sample(&self, u: f64, v: f64) -> [f64; 3] {
        let (w, h) = (self.image.width, self.image.height);
        let mirror = |t: f64, n: usize| {
            let n = n as f64;
            let t = t.rem_euclid(2.0 * n);
            if t < n {
                t
            } else {
                2.0 * n - t
            }
        };
        let x = (mirror(u * w as f64, w) - 0.5).clamp(0.0, (w - 1) as f64);
        let y = (mirror(v * w as f64, h) - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let plane = w * h;
        std::array::from_fn(|c| {
            let at = |xx: usize, yy: usize| f64::from(self.image.data[c * plane + yy * w + xx]);
            (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy) + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy
        })
    }
}

/// Reads every JPEG and PNG of `dir` (sorted by name, so a seed draws the
/// same photos everywhere). An empty folder is an error: a config that
/// names one means to texture with photographs.
pub fn read_photos(dir: &Path) -> Result<Vec<Arc<Photo>>> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut paths = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| DataError::io(dir, e))?.path();
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        if matches!(ext.as_deref(), Some("jpg" | "jpeg" | "png")) {
            paths.push(path);
        }
    }
    paths.sort();
    if paths.is_empty() {
        return Err(DataError::Invalid(format!("{}: no .jpg or .png photographs to texture the scenes with", dir.display())));
    }
    paths
        .iter()
        .map(|p| {
            let image = ramdepth_data::formats::raster::read_image_checked(p, |w, h| {
                if w < 8 || h < 8 || w * h > 4096 * 4096 {
                    Err(DataError::Invalid(format!("{}: a texture photograph must be 8×8 to 4096×4096 pixels, found {w}×{h}", p.display())))
                } else {
                    Ok(())
                }
            })?;
            Ok(Arc::new(Photo::new(p.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned()), image)))
        })
        .collect()
}

/// The pattern family of a texture.
#[derive(Clone, Debug, PartialEq)]
enum Pattern {
    /// fBm mapped through the palette.
    Noise,
    /// A 3D checker whose squares are shaded by noise.
    Checker,
    /// Random-coloured cells with noise detail.
    Patches,
    /// A photograph on each face's plane.
    Photo(PhotoMapping),
}

/// How a photograph lies on the faces: its width in scene units, a turn in
/// the face's plane, an offset and a colour gain.
#[derive(Clone, Debug, PartialEq)]
struct PhotoMapping {
    photo: Arc<Photo>,
    width: f64,
    angle: f64,
    offset: [f64; 2],
    gain: [f64; 3],
}

/// A random coloured solid texture.
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    pattern: Pattern,
    /// Base frequency, cycles per scene unit.
    frequency: f64,
    palette: [[f64; 3]; 3],
    seed: u64,
}

fn random_colour(rng: &mut impl Rng) -> [f64; 3] {
    // Random hue, fairly saturated, mid brightness: clear of 0 and 1 so
    // lighting variations rarely clip.
    let h = rng.random::<f64>() * 6.0;
    let (s, v) = (rng.random_range(0.4..0.9), rng.random_range(0.35..0.9));
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

impl Texture {
    /// A random texture whose finest features are around `1 / (8 · frequency)`.
    pub fn random(rng: &mut impl Rng, frequency: f64) -> Self {
        let pattern = match rng.random_range(0..3) {
            0 => Pattern::Noise,
            1 => Pattern::Checker,
            _ => Pattern::Patches,
        };
        Self {
            pattern,
            frequency: frequency * rng.random_range(0.7..1.4),
            palette: [random_colour(rng), random_colour(rng), random_colour(rng)],
            seed: rng.random(),
        }
    }

    fn mix(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
    }

    /// A photograph of `photos`, `width` scene units across (drawn around
    /// it), turned, shifted and tinted at random.
    pub fn photo(rng: &mut impl Rng, photos: &[Arc<Photo>], width: f64) -> Self {
        let photo = photos[rng.random_range(0..photos.len())].clone();
        let tint = rng.random_range(0.75..1.1);
        let mapping = PhotoMapping {
            photo,
            width: width * rng.random_range(0.6..1.6),
            angle: rng.random_range(0.0..std::f64::consts::TAU),
            offset: [rng.random(), rng.random()],
            gain: std::array::from_fn(|_| tint * rng.random_range(0.85..1.15)),
        };
        Self { pattern: Pattern::Photo(mapping), frequency: 1.0, palette: [[0.0; 3]; 3], seed: 0 }
    }

    /// RGB in [0, 1] at point `p` (scene units, before the global scale) of
    /// a face whose normal is `normal` (unit; photo textures lie in its
    /// plane, the procedural ones ignore it).
    pub fn colour(&self, p: [f64; 3], normal: [f64; 3]) -> [f64; 3] {
        let q = p.map(|v| v * self.frequency);
        let [a, b, c] = self.palette;
        match &self.pattern {
            Pattern::Photo(m) => {
                let (eu, ev) = face_axes(normal);
                let dot = |x: [f64; 3], y: [f64; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
                let (x, y) = (dot(p, eu) / m.width, dot(p, ev) / m.width);
                let (s, co) = m.angle.sin_cos();
                let rgb = m.photo.sample(co * x - s * y + m.offset[0], s * x + co * y + m.offset[1]);
                std::array::from_fn(|i| rgb[i] * m.gain[i])
            }
            Pattern::Noise => {
                let n = fbm(q, 4, self.seed);
                let base = if n < 0.5 { Self::mix(a, b, n * 2.0) } else { Self::mix(b, c, n * 2.0 - 1.0) };
                base.map(|v| v * (0.7 + 0.6 * value_noise(q.map(|x| x * 4.0), self.seed ^ 0xABCD)))
            }
            Pattern::Checker => {
                let cell = (q[0].floor() + q[1].floor() + q[2].floor()) as i64;
                let n = fbm(q.map(|x| x * 2.0), 3, self.seed);
                let base = if cell.rem_euclid(2) == 0 { a } else { b };
                Self::mix(base, c, 0.6 * n)
            }
            Pattern::Patches => {
                let cell = q.map(|v| (v * 0.7).floor() as i64);
                let pick = hash(cell[0], cell[1], cell[2], self.seed);
                let base = if pick < 0.33 {
                    a
                } else if pick < 0.66 {
                    b
                } else {
                    c
                };
                let n = fbm(q.map(|x| x * 1.5), 3, self.seed ^ 0x5555);
                base.map(|v| v * (0.55 + 0.9 * n))
            }
        }
        .map(|v| v.clamp(0.0, 1.0))
    }
}

/// Two unit axes spanning the plane orthogonal to `n`, the same for every
/// point of a face (and so for every view of it).
fn face_axes(n: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let up = if n[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
    let u = cross(up, n);
    let len = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
    let u = u.map(|x| x / len);
    (u, cross(n, u))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_is_in_range_and_deterministic() {
        for i in 0..200 {
            let p = [i as f64 * 0.37, -(i as f64) * 0.11, 3.0];
            let n = fbm(p, 4, 5);
            assert!((0.0..1.0).contains(&n));
            assert_eq!(n, fbm(p, 4, 5));
        }
    }

    #[test]
    fn textures_have_contrast_at_their_frequency() {
        let mut rng = ramdepth_data::rng::SeededRng::seed_from_u64(1);
        for _ in 0..12 {
            let t = Texture::random(&mut rng, 8.0);
            // Samples a few features apart differ: there is something to match.
            let cols: Vec<[f64; 3]> = (0..64).map(|i| t.colour([i as f64 * 0.05, 0.3, 0.7], [0.0, 0.0, 1.0])).collect();
            let mean = cols.iter().map(|c| c[0] + c[1] + c[2]).sum::<f64>() / 64.0;
            let var = cols.iter().map(|c| (c[0] + c[1] + c[2] - mean).powi(2)).sum::<f64>() / 64.0;
            assert!(var > 1e-3, "texture too flat: {var}");
            assert!(cols.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    fn two_by_two() -> Arc<Photo> {
        // Channel 0 of the pixels: 0.1 0.2 / 0.3 0.4 (channels 1, 2 zero).
        let mut image = Image::zeros(2, 2);
        image.data[..4].copy_from_slice(&[0.1, 0.2, 0.3, 0.4]);
        Arc::new(Photo::new("2x2", image))
    }

    #[test]
    fn photos_sample_bilinearly_and_mirror_at_the_edges() {
        let p = two_by_two();
        // Pixel centres are at (i + 0.5) / 2 photo widths.
        assert!((p.sample(0.25, 0.25)[0] - 0.1).abs() < 1e-6);
        assert!((p.sample(0.75, 0.75)[0] - 0.4).abs() < 1e-6);
        assert!((p.sample(0.5, 0.25)[0] - 0.15).abs() < 1e-6, "halfway between 0.1 and 0.2");
        // Mirrored: just past the right edge reads the right column again.
        assert!((p.sample(1.25, 0.25)[0] - 0.2).abs() < 1e-6);
        assert!((p.sample(-0.25, 0.25)[0] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn a_photo_lies_in_its_face_plane() {
        let t = Texture {
            pattern: Pattern::Photo(PhotoMapping { photo: two_by_two(), width: 1.0, angle: 0.0, offset: [0.0, 0.0], gain: [1.0; 3] }),
            frequency: 1.0,
            palette: [[0.0; 3]; 3],
            seed: 0,
        };
        // Moving along the normal does not change the colour; moving in the
        // plane does.
        let n = [0.0, 0.0, 1.0];
        let a = t.colour([0.25, 0.25, 0.0], n);
        assert_eq!(a, t.colour([0.25, 0.25, 3.0], n));
        assert_ne!(a, t.colour([0.75, 0.25, 0.0], n));
        // The axes are orthonormal and orthogonal to the normal, also for a vertical normal's fallback.
        for n in [[0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [0.0, 0.6, -0.8]] {
            let (u, v) = face_axes(n);
            let dot = |x: [f64; 3], y: [f64; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
            for (x, y, want) in [(u, u, 1.0), (v, v, 1.0), (u, v, 0.0), (u, n, 0.0), (v, n, 0.0)] {
                assert!((dot(x, y) - want).abs() < 1e-12, "{n:?}");
            }
        }
    }

    #[test]
    fn the_shipped_photographs_read_and_an_empty_folder_is_refused() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/textures");
        let photos = read_photos(&dir).unwrap();
        assert!(photos.len() >= 8, "{} photographs", photos.len());
        assert!(photos.iter().all(|p| p.image.width >= 200 && p.image.height >= 200));
        let empty = tempfile::tempdir().unwrap();
        let err = read_photos(empty.path()).unwrap_err().to_string();
        assert!(err.contains(&empty.path().display().to_string()) && err.contains("no .jpg or .png"), "{err}");
    }
}
