//! Synthetic UnrealStereo4K: scenes `{scene:05d}` of frames along a smooth
//! trajectory, each a rectified stereo pair: `Image{0,1}/*.png` (RGBA),
//! `Extrinsics{0,1}/*.txt`, and disparity `Disp{0,1}/*.npy` (f32, 0 for sky)
//! or RAMDepth's quarter-resolution `Disp{0,1}/*.png` (uint16 × 256, K in
//! the extrinsics files then at 4× the image size, as the real 4K files).
//! Frame lists `train.txt`, `val.txt`, `test.txt` list whole scenes' frames.

use std::path::Path;

use rand::Rng;
use std::sync::Arc;

use crate::texture::Photo;

use crate::rig::{stereo_partner, trajectory};
use crate::scene::build_scene;
use crate::{draw_scale, render_view, split_of, Files, SynthConfig, SynthDataset, SynthScene};
use ramdepth_data::datasets::{Split, UnrealDisparity};
use ramdepth_data::error::{write_bytes, Result};
use ramdepth_data::formats::npy::write_npy_f32;
use ramdepth_data::formats::raster::{write_png, write_png_u16};
use ramdepth_data::formats::unreal::{encode_png_disparity, write_unreal_camera, UnrealCamera};
use ramdepth_data::geometry::scale_intrinsics;
use ramdepth_data::sample::ViewId;

/// Default stereo baseline in scene units (before the global scale).
pub const BASELINE: f64 = 0.3;

pub(super) fn generate(config: &SynthConfig, photos: &[Arc<Photo>], range: (f64, f64), rng: &mut impl Rng) -> Vec<SynthScene> {
    (0..config.scenes)
        .map(|i| {
            let (left, ahead) = trajectory(config.views, config.width, config.height, rng);
            let baseline = draw_scale(config.stereo_baseline, rng);
            let right: Vec<_> = left.iter().map(|c| stereo_partner(c, baseline)).collect();
            let centres: Vec<[f64; 3]> = left.iter().chain(&right).map(|c| c.centre()).collect();
            let scene = build_scene(config.kind, &centres, &ahead, None, photos, rng);
            let scale = draw_scale(range, rng);
            let mut views = Vec::with_capacity(2 * config.views);
            for (f, (l, r)) in left.iter().zip(&right).enumerate() {
                views.push(render_view(&scene, l, scale, config.supersample, ViewId { index: f, camera: 0 }));
                views.push(render_view(&scene, r, scale, config.supersample, ViewId { index: f, camera: 1 }));
            }
            SynthScene { name: format!("{i:05}"), split: split_of(i, config.scenes), scale, views, pairs: Vec::new(), low_res_depth: Vec::new() }
        })
        .collect()
}

pub(super) fn write(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    let quarter = dataset.config.unreal_disparity == UnrealDisparity::QuarterPng;
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        // The scene's (scaled) baseline, from its first stereo pair.
        let b = ramdepth_data::formats::unreal::baseline(&scene.views[0].camera.e, &scene.views[1].camera.e);
        for v in &scene.views {
            let (c, f) = (v.id.camera, v.id.index);
            let name = format!("{f:05}");
            files.add(write_png(&dir.join(format!("Image{c}")).join(format!("{name}.png")), &v.image, true))?;
            let file_k = if quarter { scale_intrinsics(&v.camera.k, 4.0, 4.0) } else { v.camera.k };
            let cam = UnrealCamera { intrinsic: file_k, extrinsic: v.camera.e };
            files.add(write_unreal_camera(&dir.join(format!("Extrinsics{c}")).join(format!("{name}.txt")), &cam))?;
            // Disparity at the image resolution: fx·B/z, 0 where nothing.
            let fb = v.camera.k[0][0] * b;
            let disp: Vec<f32> = v.depth.iter().map(|&z| if z > 0.0 { (fb / f64::from(z)) as f32 } else { 0.0 }).collect();
            let (w, h) = (v.camera.width, v.camera.height);
            if quarter {
                let raw: Vec<u16> = disp.iter().map(|&d| encode_png_disparity(d)).collect();
                files.add(write_png_u16(&dir.join(format!("Disp{c}")).join(format!("{name}.png")), w, h, &raw))?;
            } else {
                files.add(write_npy_f32(&dir.join(format!("Disp{c}")).join(format!("{name}.npy")), &[h, w], &disp))?;
            }
        }
    }
    for split in [Split::Train, Split::Val, Split::Test] {
        let lines: String = dataset
            .scenes
            .iter()
            .filter(|s| s.split == split)
            .flat_map(|s| s.views.iter().filter(|v| v.id.camera == 0).map(move |v| format!("{}/Image0/{:05}.png\n", s.name, v.id.index)))
            .collect();
        files.add(write_bytes(&out.join(format!("{}.txt", split.name())), lines.as_bytes()))?;
    }
    Ok(())
}
