//! Synthetic TartanAir: `synth{kind}/Easy/P{nnn}/` with `image_left/*.png`,
//! `depth_left/*_left_depth.npy` (`<f4`, metres, (H, W); sky a large finite
//! depth as in the real data) and `pose_left.txt` (NED camera-to-world
//! quaternions). The camera is TartanAir's: 90° horizontal field of view.

use std::path::Path;

use rand::Rng;
use std::sync::Arc;

use crate::texture::Photo;

use crate::rig::trajectory;
use crate::scene::{build_scene, SceneKind};
use crate::{draw_scale, render_view, split_of, Files, SynthConfig, SynthDataset, SynthScene};
use ramdepth_data::error::Result;
use ramdepth_data::formats::npy::write_npy_f32;
use ramdepth_data::formats::raster::write_png;
use ramdepth_data::formats::tartanair_pose::write_tartanair_poses;
use ramdepth_data::sample::ViewId;

/// Depth written where the ray hits nothing (TartanAir's sky is a large
/// finite depth, removed by the 100 m limit).
pub const SKY_DEPTH: f32 = 10_000.0;

/// Trajectory name of scene `i`.
pub fn trajectory_name(kind: SceneKind, i: usize) -> String {
    let env = match kind {
        SceneKind::Room => "synthroom",
        SceneKind::GroundBoxes => "synthboxes",
    };
    format!("{env}/Easy/P{i:03}")
}

pub(super) fn generate(config: &SynthConfig, photos: &[Arc<Photo>], range: (f64, f64), rng: &mut impl Rng) -> Vec<SynthScene> {
    (0..config.scenes)
        .map(|i| {
            let (cams, ahead) = trajectory(config.views, config.width, config.height, rng);
            let centres: Vec<[f64; 3]> = cams.iter().map(|c| c.centre()).collect();
            let scene = build_scene(config.kind, &centres, &ahead, None, photos, rng);
            let scale = draw_scale(range, rng);
            let views = cams.iter().enumerate().map(|(f, c)| render_view(&scene, c, scale, config.supersample, ViewId::new(f))).collect();
            SynthScene { name: trajectory_name(config.kind, i), split: split_of(i, config.scenes), scale, views, pairs: Vec::new(), low_res_depth: Vec::new() }
        })
        .collect()
}

pub(super) fn write(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        for v in &scene.views {
            let f = v.id.index;
            files.add(write_png(&dir.join("image_left").join(format!("{f:06}_left.png")), &v.image, false))?;
            let depth: Vec<f32> = v.depth.iter().map(|&d| if d > 0.0 { d } else { SKY_DEPTH }).collect();
            files.add(write_npy_f32(&dir.join("depth_left").join(format!("{f:06}_left_depth.npy")), &[v.camera.height, v.camera.width], &depth))?;
        }
        let poses: Vec<_> = scene.views.iter().map(|v| v.camera.e).collect();
        files.add(write_tartanair_poses(&dir.join("pose_left.txt"), &poses))?;
    }
    Ok(())
}
