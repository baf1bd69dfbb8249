//! Synthetic BlendedMVS: 24-hex scan ids, JPEG images (plus `_masked`),
//! cams with a 4-value depth line, pair.txt, PFM depth (0 = no surface),
//! `BlendedMVS_training.txt` and a CRLF `validation_list.txt` (Val and Test
//! scenes, as the real list is RAMDepth's test set).

use std::path::Path;

use rand::Rng;
use std::sync::Arc;

use crate::texture::Photo;

use crate::render::{pair_entries, pair_entries_by_distance, pair_entries_to_the_right};
use crate::rig::{cluster, Rig};
use crate::scene::{build_scene, SceneKind};
use crate::{draw_scale, render_view, split_of, Files, SynthConfig, SynthDataset, SynthScene};
use ramdepth_data::datasets::blendedmvs::{TRAINING_LIST, VALIDATION_LIST};
use ramdepth_data::datasets::Split;
use ramdepth_data::error::{write_bytes, Result};
use ramdepth_data::formats::cam::{write_cam, DepthLine};
use ramdepth_data::formats::pair::write_pair;
use ramdepth_data::formats::pfm::write_pfm;
use ramdepth_data::formats::raster::write_jpeg;
use ramdepth_data::sample::{Image, ViewId};

/// JPEG quality of the written images (the real ones are JPEG too).
pub const JPEG_QUALITY: u8 = 95;

pub(super) fn generate(config: &SynthConfig, photos: &[Arc<Photo>], range: (f64, f64), rng: &mut impl Rng) -> Vec<SynthScene> {
    (0..config.scenes)
        .map(|i| {
            let name = format!("{:024x}", rng.random::<u128>() & ((1u128 << 96) - 1));
            let rig = cluster(config.rig, config.views, config.width, config.height, config.kind == SceneKind::GroundBoxes, config.spread, rng);
            let (cams, centres) = (&rig.cameras, rig.cameras.iter().map(|c| c.centre()).collect::<Vec<_>>());
            let scene = build_scene(config.kind, &centres, &rig.focus, rig.ground, photos, rng);
            let scale = draw_scale(range, rng);
            let views: Vec<_> = cams.iter().enumerate().map(|(v, c)| render_view(&scene, c, scale, config.supersample, ViewId::new(v))).collect();
            let scaled: Vec<_> = views.iter().map(|v| v.camera.clone()).collect();
            let depths: Vec<Vec<f32>> = views.iter().map(|v| v.depth.clone()).collect();
            // A rig's sources are its nearest views (one ring side away), as a
            // rig's user would pick them; otherwise BlendedMVS's overlap score.
            let pairs = match config.rig {
                Rig::Orbit => pair_entries(&scaled, &depths, 10),
                Rig::GroundRing | Rig::GroundCloud => pair_entries_by_distance(&scaled, 10),
                Rig::GroundTrack => pair_entries_to_the_right(&scaled, 10),
            };
            SynthScene { name, split: split_of(i, config.scenes), scale, views, pairs, low_res_depth: Vec::new() }
        })
        .collect()
}

/// A 4-value depth line (min, interval, planes, max) around a view's depth.
fn depth_line(depth: &[f32]) -> DepthLine {
    let valid = depth.iter().filter(|d| **d > 0.0).map(|&d| f64::from(d));
    let (lo, hi) = valid.fold((f64::INFINITY, 0.0f64), |(a, b), d| (a.min(d), b.max(d)));
    let (min, max) = if lo.is_finite() { (lo * 0.95, hi * 1.05) } else { (0.0, 0.0) };
    let planes = 128.0;
    DepthLine::Full { min, interval: (max - min) / (planes - 1.0), planes, max }
}

pub(super) fn write(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        for v in &scene.views {
            let id = v.id.index;
            let (w, h) = (v.camera.width, v.camera.height);
            files.add(write_jpeg(&dir.join("blended_images").join(format!("{id:08}.jpg")), &v.image, JPEG_QUALITY))?;
            // The masked variant blacks out pixels without depth.
            let mut masked = Image { data: v.image.data.clone(), ..v.image.clone() };
            for c in 0..3 {
                for (i, d) in v.depth.iter().enumerate() {
                    if *d <= 0.0 {
                        masked.data[c * w * h + i] = 0.0;
                    }
                }
            }
            files.add(write_jpeg(&dir.join("blended_images").join(format!("{id:08}_masked.jpg")), &masked, JPEG_QUALITY))?;
            files.add(write_cam(&dir.join("cams").join(format!("{id:08}_cam.txt")), &v.camera.e, &v.camera.k, depth_line(&v.depth)))?;
            files.add(write_pfm(&dir.join("rendered_depth_maps").join(format!("{id:08}.pfm")), w, h, &v.depth))?;
        }
        files.add(write_pair(&dir.join("cams").join("pair.txt"), &scene.pairs))?;
    }
    let list =
        |keep: &dyn Fn(&Split) -> bool, eol: &str| -> String { dataset.scenes.iter().filter(|s| keep(&s.split)).map(|s| format!("{}{eol}", s.name)).collect() };
    files.add(write_bytes(&out.join(TRAINING_LIST), list(&|s| *s == Split::Train, "\n").as_bytes()))?;
    files.add(write_bytes(&out.join(VALIDATION_LIST), list(&|s| *s != Split::Train, "\r\n").as_bytes()))?;
    Ok(())
}
