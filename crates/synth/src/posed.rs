//! Synthetic scenes in the other inputs of `ramdepth predict`, rendered as
//! the COLMAP ones ([`crate::colmap`], a cluster of views in an arbitrary
//! scale) and laid out as:
//!
//! ```text
//! nerfstudio:          <out>/<scene>/transforms.json                 per-frame intrinsics, camera-to-world in OpenGL axes
//!                      <out>/<scene>/images/frame_00001.png ...
//!                      <out>/<scene>/depth/frame_00001.png ...       16-bit PNG, millimetres (depth_unit_scale_factor 1e-3)
//! posed-video:         <out>/<scene>/images/000000.png ...
//!                      <out>/<scene>/depth/000000.png ...            16-bit PNG, millimetres
//!                      <out>/<scene>/K.txt, poses.txt                camera-to-world, one 4×4 per line
//! colmap-undistorted:  the COLMAP layout, each image cropped by 0–3 pixels on every side as
//!                      `colmap image_undistorter` leaves them, one PINHOLE camera per image
//! ```
//!
//! Depth beyond the 16-bit PNG's 65.535 m is written as 0 (no depth).

use std::path::Path;

use rand::Rng;

use crate::{Files, SynthConfig, SynthDataset, SynthScene, SynthView};
use ramdepth_data::error::{DataError, Result};
use ramdepth_data::formats::colmap::ColmapCamera;
use ramdepth_data::formats::posed_video::{format_k_txt, format_poses_txt, K_TXT, POSES_TXT};
use ramdepth_data::formats::raster::{write_png, write_png_u16};
use ramdepth_data::formats::transforms_json::{format_transforms, FrameToWrite, TRANSFORMS_JSON};
use ramdepth_data::geometry::{crop_intrinsics, invert_rigid};
use ramdepth_data::sample::Image;

/// Image (and depth) stem of view `v` in the nerfstudio layout.
pub fn nerfstudio_stem(v: usize) -> String {
    format!("frame_{:05}", v + 1)
}

/// Image (and depth) stem of view `v` in the posed video layout.
pub fn video_stem(v: usize) -> String {
    format!("{v:06}")
}

/// Depth in millimetres as 16-bit values; 0 where there is none or it is
/// beyond 65.535 m.
pub fn millimetres(depth: &[f32]) -> Vec<u16> {
    depth
        .iter()
        .map(|&d| {
            let mm = (f64::from(d) * 1000.0).round();
            if mm > 0.0 && mm <= 65535.0 {
                mm as u16
            } else {
                0
            }
        })
        .collect()
}

fn write_depth_png(path: &Path, view: &SynthView, files: &mut Files) -> Result<()> {
    files.add(write_png_u16(path, view.camera.width, view.camera.height, &millimetres(&view.depth)))
}

pub(super) fn write_transforms(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        let mut names = Vec::new();
        for (v, view) in scene.views.iter().enumerate() {
            let stem = nerfstudio_stem(v);
            let (image, depth) = (format!("images/{stem}.png"), format!("depth/{stem}.png"));
            files.add(write_png(&dir.join(&image), &view.image, false))?;
            write_depth_png(&dir.join(&depth), view, files)?;
            names.push((image, depth));
        }
        let cameras: Vec<ColmapCamera> =
            scene.views.iter().enumerate().map(|(v, s)| ColmapCamera::from_pinhole_k(v as u32 + 1, s.camera.width, s.camera.height, &s.camera.k)).collect();
        let frames: Vec<FrameToWrite> = scene
            .views
            .iter()
            .zip(&cameras)
            .zip(&names)
            .map(|((view, camera), (image, depth))| FrameToWrite { file_path: image, depth_file_path: Some(depth), camera, extrinsic: view.camera.e })
            .collect();
        files.add(ramdepth_data::error::write_bytes(&dir.join(TRANSFORMS_JSON), format_transforms(&frames).as_bytes()))?;
    }
    Ok(())
}

pub(super) fn write_posed_video(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        let first = &scene.views[0].camera;
        if scene.views.iter().any(|v| v.camera.k != first.k || (v.camera.width, v.camera.height) != (first.width, first.height)) {
            return Err(DataError::Invalid(format!("synthetic posed video {}: the frames do not share one camera", scene.name)));
        }
        for (v, view) in scene.views.iter().enumerate() {
            files.add(write_png(&dir.join("images").join(format!("{}.png", video_stem(v))), &view.image, false))?;
            write_depth_png(&dir.join("depth").join(format!("{}.png", video_stem(v))), view, files)?;
        }
        files.add(ramdepth_data::error::write_bytes(&dir.join(K_TXT), format_k_txt(&first.k).as_bytes()))?;
        let poses: Vec<_> = scene.views.iter().map(|v| invert_rigid(&v.camera.e)).collect();
        files.add(ramdepth_data::error::write_bytes(&dir.join(POSES_TXT), format_poses_txt(&poses).as_bytes()))?;
    }
    Ok(())
}

/// The `(left, top, right, bottom)` window of a view: image, depth and K.
fn crop_view(view: &SynthView, (left, top, right, bottom): (usize, usize, usize, usize)) -> SynthView {
    let (w, h) = (view.camera.width, view.camera.height);
    let (nw, nh) = (w - left - right, h - top - bottom);
    let mut image = Image::zeros(nw, nh);
    let mut depth = Vec::with_capacity(nw * nh);
    for y in 0..nh {
        for x in 0..nw {
            for c in 0..3 {
                *image.at_mut(c, x, y) = view.image.at(c, x + left, y + top);
            }
            depth.push(view.depth[(y + top) * w + x + left]);
        }
    }
    let mut camera = view.camera.clone();
    camera.k = crop_intrinsics(&camera.k, left as f64, top as f64);
    (camera.width, camera.height) = (nw, nh);
    SynthView { id: view.id, camera, image, depth }
}

/// COLMAP scenes whose images are each cropped by 0–3 pixels on every side
/// (images at least 16 pixels a side are cropped).
pub(super) fn generate_undistorted(
    config: &SynthConfig,
    photos: &[std::sync::Arc<crate::texture::Photo>],
    range: (f64, f64),
    rng: &mut impl Rng,
) -> Vec<SynthScene> {
    let mut scenes = crate::colmap::generate(config, photos, range, rng);
    for scene in &mut scenes {
        for view in &mut scene.views {
            if view.camera.width >= 16 && view.camera.height >= 16 {
                let margins = (rng.random_range(0..4), rng.random_range(0..4), rng.random_range(0..4), rng.random_range(0..4));
                *view = crop_view(view, margins);
            }
        }
    }
    scenes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn millimetres_round_and_drop_what_16_bits_cannot_hold() {
        assert_eq!(millimetres(&[0.0, 1.2344, 65.535, 65.6, -1.0, f32::NAN]), vec![0, 1234, 65535, 0, 0, 0]);
    }
}
