//! Procedural solid textures: colour as a function of the 3D surface point,
//! so every view sees the same pattern without any UV mapping. They are
//! high-frequency and coloured so photometric matching has signal
//! everywhere.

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

/// The pattern family of a texture.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Pattern {
    /// fBm mapped through the palette.
    Noise,
    /// A 3D checker whose squares are shaded by noise.
    Checker,
    /// Random-coloured cells with noise detail.
    Patches,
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

    /// RGB in [0, 1] at point `p` (scene units, before the global scale).
    pub fn colour(&self, p: [f64; 3]) -> [f64; 3] {
        let q = p.map(|v| v * self.frequency);
        let [a, b, c] = self.palette;
        match self.pattern {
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
            let cols: Vec<[f64; 3]> = (0..64).map(|i| t.colour([i as f64 * 0.05, 0.3, 0.7])).collect();
            let mean = cols.iter().map(|c| c[0] + c[1] + c[2]).sum::<f64>() / 64.0;
            let var = cols.iter().map(|c| (c[0] + c[1] + c[2] - mean).powi(2)).sum::<f64>() / 64.0;
            assert!(var > 1e-3, "texture too flat: {var}");
            assert!(cols.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
        }
    }
}
