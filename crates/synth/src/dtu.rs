//! Synthetic DTU in both of MVSNet's layouts, in millimetres, with one
//! camera rig shared by every scan (as DTU's robot arm):
//!
//! * training: `Cameras/train/{v:08d}_cam.txt` with K for the quarter-size
//!   depth maps and a `min interval` depth line, `Cameras/pair.txt`,
//!   `Rectified/scan{N}_train/rect_{v+1:03d}_{l}_r5000.png` for 7 lights,
//!   `Depths/scan{N}_train/depth_map_{v:04d}.pfm` at a quarter of the image
//!   size (rendered with the quarter-size camera, like the real 160×128 maps);
//! * test: `scan{N}/images/{v:08d}.jpg`, `scan{N}/cams/{v:08d}_cam.txt` (K at
//!   the image size), `scan{N}/pair.txt`.
//!
//! Scan numbers come from the real split lists, so `Split::Train/Val/Test`
//! work on the result.

use std::path::Path;

use rand::Rng;
use std::sync::Arc;

use crate::texture::Photo;

use crate::render::{entries_from_scores, pair_score, render};
use crate::rig::dtu_rig;
use crate::scene::build_scene;
use crate::{draw_scale, render_view, split_of, Files, SynthConfig, SynthDataset, SynthDepth, SynthScene};
use ramdepth_data::datasets::dtu::{LIGHTS, TEST_SCANS, TRAIN_SCANS, VAL_SCANS};
use ramdepth_data::datasets::Split;
use ramdepth_data::error::{DataError, Result};
use ramdepth_data::formats::cam::{write_cam, DepthLine};
use ramdepth_data::formats::pair::write_pair;
use ramdepth_data::formats::pfm::write_pfm;
use ramdepth_data::formats::raster::{write_jpeg, write_png};
use ramdepth_data::sample::{Image, ViewId};

/// Brightness gain of each light (a stand-in for DTU's 7 light settings).
pub const LIGHT_GAINS: [f32; LIGHTS] = [0.6, 0.72, 0.85, 1.0, 1.1, 1.22, 1.35];

/// The image of a view under light `l`: colour × gain, clipped to [0, 1].
pub fn dtu_light(image: &Image, light: usize) -> Image {
    Image { data: image.data.iter().map(|v| (v * LIGHT_GAINS[light]).clamp(0.0, 1.0)).collect(), ..image.clone() }
}

/// Depth planes of MVSNet's `min interval` reading.
const PLANES: f64 = 192.0;

pub(super) fn generate(config: &SynthConfig, photos: &[Arc<Photo>], range: (f64, f64), rng: &mut impl Rng) -> Result<Vec<SynthScene>> {
    if !config.width.is_multiple_of(4) || !config.height.is_multiple_of(4) {
        return Err(DataError::Invalid(format!(
            "synthetic DTU: {}×{} must be divisible by 4 (depth maps are a quarter of the images)",
            config.width, config.height
        )));
    }
    let rig = dtu_rig(config.views, config.width, config.height);
    let centres: Vec<[f64; 3]> = rig.iter().map(|c| c.centre()).collect();
    // One scale for all scans: their cameras are shared.
    let scale = draw_scale(range, rng);
    let (mut train, mut val, mut test) = (TRAIN_SCANS.iter(), VAL_SCANS.iter(), TEST_SCANS.iter());
    let n = config.views;
    let mut scores = vec![vec![0.0; n]; n];
    let mut scenes = Vec::with_capacity(config.scenes);
    for i in 0..config.scenes {
        let split = split_of(i, config.scenes);
        let number = match split {
            Split::Val => val.next(),
            Split::Test => test.next(),
            _ => train.next(),
        }
        .ok_or_else(|| DataError::Invalid("synthetic DTU: more scenes than DTU has scans".into()))?;
        let scene = build_scene(config.kind, &centres, &[[0.0, 0.0, 0.0]], None, photos, rng);
        let views: Vec<_> = rig.iter().enumerate().map(|(v, c)| render_view(&scene, c, scale, config.supersample, ViewId::new(v))).collect();
        let low_res_depth = rig
            .iter()
            .enumerate()
            .map(|(v, c)| {
                let quarter = c.downscaled(4);
                let (_, depth) = render(&scene, &quarter, 1);
                SynthDepth { id: ViewId::new(v), camera: quarter.scaled(scale), depth: depth.into_iter().map(|d| (f64::from(d) * scale) as f32).collect() }
            })
            .collect();
        let cams: Vec<_> = views.iter().map(|v| v.camera.clone()).collect();
        let depths: Vec<Vec<f32>> = views.iter().map(|v| v.depth.clone()).collect();
        for a in 0..n {
            for b in 0..n {
                if a != b {
                    scores[a][b] += pair_score(&cams, &depths, a, b);
                }
            }
        }
        scenes.push(SynthScene { name: format!("scan{number}"), split, scale, views, pairs: Vec::new(), low_res_depth });
    }
    // pair.txt is shared too: scores summed over the scans.
    let pairs = entries_from_scores(&scores, 10);
    for s in &mut scenes {
        s.pairs = pairs.clone();
    }
    Ok(scenes)
}

pub(super) fn write(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    let first = &dataset.scenes[0];
    // The shared depth line spans every scan's depth.
    let all = dataset.scenes.iter().flat_map(|s| s.views.iter().flat_map(|v| v.depth.iter())).filter(|d| **d > 0.0);
    let (lo, hi) = all.fold((f64::INFINITY, 0.0f64), |(a, b), &d| (a.min(f64::from(d)), b.max(f64::from(d))));
    let min = if lo.is_finite() { (lo * 0.9).floor() } else { 0.0 };
    let interval = ((hi * 1.1 - min) / PLANES).max(1e-3);
    for (v, low) in first.views.iter().zip(&first.low_res_depth) {
        let path = out.join("Cameras").join("train").join(format!("{:08}_cam.txt", v.id.index));
        files.add(write_cam(&path, &low.camera.e, &low.camera.k, DepthLine::MinInterval(min, interval)))?;
    }
    files.add(write_pair(&out.join("Cameras").join("pair.txt"), &first.pairs))?;
    for scene in &dataset.scenes {
        let rect = out.join("Rectified").join(format!("{}_train", scene.name));
        let depths = out.join("Depths").join(format!("{}_train", scene.name));
        let test = out.join(&scene.name);
        for (v, low) in scene.views.iter().zip(&scene.low_res_depth) {
            let id = v.id.index;
            for l in 0..LIGHTS {
                files.add(write_png(&rect.join(format!("rect_{:03}_{l}_r5000.png", id + 1)), &dtu_light(&v.image, l), false))?;
            }
            files.add(write_pfm(&depths.join(format!("depth_map_{id:04}.pfm")), low.camera.width, low.camera.height, &low.depth))?;
            files.add(write_jpeg(&test.join("images").join(format!("{id:08}.jpg")), &v.image, crate::blendedmvs::JPEG_QUALITY))?;
            files.add(write_cam(&test.join("cams").join(format!("{id:08}_cam.txt")), &v.camera.e, &v.camera.k, DepthLine::MinInterval(min, interval)))?;
        }
        files.add(write_pair(&test.join("pair.txt"), &scene.pairs))?;
    }
    Ok(())
}
