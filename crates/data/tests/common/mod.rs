//! Shared helpers: generating a layout on disk, comparing loaded samples
//! with the generated scene, and the geometric consistency check.

#![allow(dead_code)]

use std::path::Path;

use ramdepth_data::geometry::{backproject, invert3, project, transform_point, Mat3, Mat4};
use ramdepth_data::{DepthMap, Image, MultiViewDataset, MultiViewSample};
use ramdepth_synth::{self as synth, Format, SynthConfig, SynthDataset};

/// Generates `format` with `config` and writes it under `dir`.
pub fn write(format: Format, config: &SynthConfig, dir: &Path) -> SynthDataset {
    let data = synth::generate(format, config).expect("generate");
    synth::write(&data, dir).expect("write");
    data
}

/// A small, fast config.
pub fn small(scenes: usize, views: usize, width: usize, height: usize) -> SynthConfig {
    SynthConfig { scenes, views, width, height, seed: 11, ..SynthConfig::default() }
}

/// An image quantised to 8 bits, as PNG stores it.
pub fn quantised(img: &Image) -> Image {
    Image { data: img.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() / 255.0).collect(), ..img.clone() }
}

/// Mean absolute difference of two images of one size.
pub fn mean_abs_diff(a: &Image, b: &Image) -> f32 {
    assert_eq!((a.width, a.height), (b.width, b.height), "image sizes");
    a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).sum::<f32>() / a.data.len() as f32
}

/// Largest absolute element difference of two matrices.
pub fn max_diff4(a: &Mat4, b: &Mat4) -> f64 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Largest absolute element difference of two 3×3 matrices.
pub fn max_diff3(a: &Mat3, b: &Mat3) -> f64 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Depth map of raw synthetic depth (0 = nothing) under a validity rule.
pub fn expected_depth(width: usize, height: usize, raw: &[f32], valid: impl Fn(f32) -> bool) -> DepthMap {
    DepthMap::from_raw(width, height, raw.iter().map(|&d| if d > 0.0 && valid(d) { d } else { 0.0 }).collect())
}

/// Outcome of projecting a reference's ground truth into one source.
#[derive(Debug, Default, Clone, Copy)]
pub struct Consistency {
    /// Reference pixels with valid depth on the stride grid.
    pub reference: usize,
    /// Those landing in a smooth, valid region of the source's depth.
    pub checked: usize,
    /// Relative depth error below 1e-3.
    pub agree: usize,
    /// Behind the surface the source sees (occluded there), by over 1 %.
    pub occluded: usize,
    /// In front of the surface the source sees, by over 1 %: impossible
    /// with correct geometry.
    pub conflict: usize,
}

impl Consistency {
    /// Fraction of the non-occluded checked points that agree.
    pub fn agreement(&self) -> f64 {
        self.agree as f64 / (self.checked - self.occluded).max(1) as f64
    }

    /// The check every dataset must pass: enough agreeing points (at least
    /// 5 % of the reference's; wide baselines occlude or leave the image a
    /// lot), nearly all non-occluded ones agreeing to 1e-3, next to no
    /// impossible ones. A
    /// transposed pose, a wrong axis convention or a wrong K scale fails it
    /// (see the `*_is_detected` tests).
    pub fn is_consistent(&self) -> bool {
        self.reference > 50 && self.agree >= (self.reference / 20).max(30) && self.agreement() > 0.95 && self.conflict * 50 <= self.checked
    }

    /// Panics with the counts unless [`Consistency::is_consistent`].
    pub fn assert_consistent(&self, what: &str) {
        assert!(self.reference > 50, "{what}: only {} reference pixels: {self:?}", self.reference);
        assert!(self.agree >= (self.reference / 20).max(30), "{what}: too few points agree: {self:?}");
        assert!(self.agreement() > 0.95, "{what}: agreement {:.3}: {self:?}", self.agreement());
        assert!(self.conflict * 50 <= self.checked, "{what}: points in front of visible surfaces: {self:?}");
    }
}

/// Back-projects the reference depth (pixels on a `ref_stride` grid) with
/// the sample's K and pose into source `k` and compares the point's depth
/// with `src_depth`, interpolated bilinearly in inverse depth over the
/// `src_stride` sub-grid of pixels where the map is exact, on planar
/// patches only (where that interpolation is exact).
pub fn consistency(sample: &MultiViewSample, k: usize, src_depth: &DepthMap, ref_stride: usize, src_stride: usize) -> Consistency {
    let (w, h) = (sample.width(), sample.height());
    let k_inv = invert3(&sample.intrinsics[0]).unwrap();
    let pose = sample.poses()[k];
    let k_src = sample.intrinsics[k + 1];
    let (sw, sh) = (src_depth.width.div_ceil(src_stride), src_depth.height.div_ceil(src_stride));
    let at = |i: usize, j: usize| -> Option<f64> {
        let idx = (j * src_stride) * src_depth.width + i * src_stride;
        src_depth.valid[idx].then(|| f64::from(src_depth.values[idx]))
    };
    let mut c = Consistency::default();
    for y in (0..h).step_by(ref_stride) {
        for x in (0..w).step_by(ref_stride) {
            if !sample.depth.valid[y * w + x] {
                continue;
            }
            c.reference += 1;
            let z = f64::from(sample.depth.values[y * w + x]);
            let p = transform_point(&pose, backproject(&k_inv, x as f64, y as f64, z));
            let Some((u, v)) = project(&k_src, p) else { continue };
            let (gu, gv) = (u / src_stride as f64, v / src_stride as f64);
            let (i0, j0) = (gu.floor(), gv.floor());
            if i0 < 0.0 || j0 < 0.0 || i0 as usize + 1 >= sw || j0 as usize + 1 >= sh {
                continue;
            }
            let (i0, j0) = (i0 as usize, j0 as usize);
            let corners = [at(i0, j0), at(i0 + 1, j0), at(i0, j0 + 1), at(i0 + 1, j0 + 1)];
            if corners.iter().any(Option::is_none) {
                continue;
            }
            let d: Vec<f64> = corners.iter().map(|v| v.unwrap()).collect();
            // Only planar patches: there inverse depth is affine in (u, v),
            // so its mixed second difference vanishes and bilinear
            // interpolation is exact. Depth edges and creases are skipped.
            let inv: Vec<f64> = d.iter().map(|z| 1.0 / z).collect();
            if (inv[0] + inv[3] - inv[1] - inv[2]).abs() > 1e-5 * inv[0] {
                continue;
            }
            let (fu, fv) = (gu - i0 as f64, gv - j0 as f64);
            let interp = (1.0 - fu) * (1.0 - fv) * inv[0] + fu * (1.0 - fv) * inv[1] + (1.0 - fu) * fv * inv[2] + fu * fv * inv[3];
            let zs = 1.0 / interp;
            let rel = (p[2] - zs) / zs;
            c.checked += 1;
            if rel.abs() < 1e-3 {
                c.agree += 1;
            } else if rel > 0.01 {
                c.occluded += 1;
            } else if rel < -0.01 {
                c.conflict += 1;
            }
        }
    }
    c
}

/// Runs the check for every source of every sample of a dataset and
/// returns the per-pair outcomes, asserting each.
pub fn check_dataset(ds: &dyn MultiViewDataset, ref_stride: usize, src_stride: usize, what: &str) -> Vec<Consistency> {
    let mut out = Vec::new();
    assert!(!ds.is_empty(), "{what}: empty dataset");
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        for k in 0..s.num_sources() {
            let src = ds.view_depth(i, k + 1).unwrap();
            let c = consistency(&s, k, &src, ref_stride, src_stride);
            c.assert_consistent(&format!("{what} sample {} source {k}", s.id));
            out.push(c);
        }
    }
    out
}

/// Rotation part transposed (a row/column-major mix-up), translation kept.
pub fn transpose_rotation(e: &Mat4) -> Mat4 {
    let mut out = *e;
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = e[c][r];
        }
    }
    out
}

/// Whether sample 0's source 0 passes the check after `corrupt` changed the sample.
pub fn passes_after(ds: &dyn MultiViewDataset, index: usize, ref_stride: usize, src_stride: usize, corrupt: impl Fn(&mut MultiViewSample)) -> bool {
    let mut s = ds.sample(index).unwrap();
    let src = ds.view_depth(index, 1).unwrap();
    corrupt(&mut s);
    consistency(&s, 0, &src, ref_stride, src_stride).is_consistent()
}
