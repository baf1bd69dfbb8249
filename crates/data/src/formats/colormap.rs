//! Colour-mapped depth previews: inverse depth between robust percentiles
//! through the turbo colormap (near = red, far = blue), invalid pixels black.
//! Inverse depth because it spreads near structure, where depth maps carry
//! their detail, over most of the colour range.

use std::path::Path;

use crate::error::Result;
use crate::formats::raster::write_png;
use crate::sample::{DepthMap, Image};

/// Turbo colormap of `t` in [0, 1] (clamped), RGB in [0, 1]: the polynomial
/// fit of Google's turbo (Mikhailov, 2019).
pub fn turbo(t: f32) -> [f32; 3] {
    let x = f64::from(t.clamp(0.0, 1.0));
    let poly = |c: [f64; 6]| c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
    let r = poly([0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943]);
    let g = poly([0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604]);
    let b = poly([0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973]);
    [r, g, b].map(|v| v.clamp(0.0, 1.0) as f32)
}

/// How depth is mapped to colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColormapOptions {
    /// Lower percentile of inverse depth mapped to 0 (far, blue).
    pub low_percentile: f64,
    /// Upper percentile mapped to 1 (near, red).
    pub high_percentile: f64,
}

impl Default for ColormapOptions {
    /// 2nd and 98th percentiles: a few outliers do not wash out the map.
    fn default() -> Self {
        Self { low_percentile: 2.0, high_percentile: 98.0 }
    }
}

/// The (low, high) inverse-depth percentiles of the valid pixels, `None`
/// without valid pixels.
pub fn inverse_depth_range(depth: &DepthMap, options: &ColormapOptions) -> Option<(f32, f32)> {
    let mut inv: Vec<f32> = depth.values.iter().zip(&depth.valid).filter(|(_, ok)| **ok).map(|(d, _)| 1.0 / d).collect();
    if inv.is_empty() {
        return None;
    }
    inv.sort_by(f32::total_cmp);
    let at = |p: f64| inv[((p.clamp(0.0, 100.0) / 100.0) * (inv.len() - 1) as f64).round() as usize];
    Some((at(options.low_percentile), at(options.high_percentile)))
}

/// A colour image of a depth map (see the module notes).
pub fn colorize_depth(depth: &DepthMap, options: &ColormapOptions) -> Image {
    let (w, h) = (depth.width, depth.height);
    let mut out = Image::zeros(w, h);
    let Some((lo, hi)) = inverse_depth_range(depth, options) else { return out };
    let span = hi - lo;
    for i in 0..w * h {
        if !depth.valid[i] {
            continue;
        }
        // A constant map has no range: show it mid-scale.
        let t = if span > 0.0 { (1.0 / depth.values[i] - lo) / span } else { 0.5 };
        let c = turbo(t);
        for (ch, v) in c.iter().enumerate() {
            out.data[ch * w * h + i] = *v;
        }
    }
    out
}

/// Writes a colour-mapped 8-bit PNG of a depth map with default options.
pub fn write_depth_png(path: &Path, depth: &DepthMap) -> Result<()> {
    write_png(path, &colorize_depth(depth, &ColormapOptions::default()), false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::raster::read_image;

    #[test]
    fn turbo_runs_blue_to_green_to_red() {
        let (lo, mid, hi) = (turbo(0.1), turbo(0.5), turbo(0.9));
        assert!(lo[2] > lo[0] && lo[2] > lo[1], "{lo:?}");
        assert!(mid[1] > mid[0] && mid[1] > mid[2], "{mid:?}");
        assert!(hi[0] > hi[1] && hi[0] > hi[2], "{hi:?}");
        for i in 0..=100 {
            assert!(turbo(i as f32 / 100.0).iter().all(|v| (0.0..=1.0).contains(v)));
        }
        assert_eq!(turbo(-3.0), turbo(0.0));
    }

    #[test]
    fn depth_png_is_black_where_invalid_and_red_where_near() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        // 100 pixels from depth 1 to 10, one invalid, one far outlier.
        let mut raw: Vec<f32> = (0..100).map(|i| 1.0 + 9.0 * i as f32 / 99.0).collect();
        raw[50] = f32::NAN;
        raw[99] = 1e6;
        let depth = DepthMap::from_raw(10, 10, raw);
        write_depth_png(&p, &depth).unwrap();
        let img = read_image(&p).unwrap();
        assert_eq!((img.width, img.height), (10, 10));
        assert_eq!([img.at(0, 0, 5), img.at(1, 0, 5), img.at(2, 0, 5)], [0.0; 3]);
        let near = [img.at(0, 0, 0), img.at(1, 0, 0), img.at(2, 0, 0)];
        // Depth 4.27: a fifth of the way up the inverse-depth range.
        let far = [img.at(0, 6, 3), img.at(1, 6, 3), img.at(2, 6, 3)];
        assert!(near[0] > near[2] && far[2] > far[0], "near {near:?} far {far:?}");
        // The outlier is clamped to the far end rather than stretching the range.
        let (lo, hi) = inverse_depth_range(&depth, &ColormapOptions::default()).unwrap();
        assert!(lo > 0.09 && hi <= 1.0, "{lo} {hi}");
    }

    #[test]
    fn depth_png_of_an_empty_map_is_black() {
        let img = colorize_depth(&DepthMap::empty(3, 2), &ColormapOptions::default());
        assert!(img.data.iter().all(|v| *v == 0.0));
        let constant = colorize_depth(&DepthMap::from_raw(2, 1, vec![2.0, 2.0]), &ColormapOptions::default());
        assert_eq!(constant.at(1, 0, 0), turbo(0.5)[1]);
    }
}
