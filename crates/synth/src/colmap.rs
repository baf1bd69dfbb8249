//! Synthetic COLMAP scenes: what a user's own reconstruction looks like to
//! `ramdepth predict`, with ground truth to test it against.
//!
//! ```text
//! <out>/<scene>/images/0000.png ...           lossless PNG
//! <out>/<scene>/sparse/cameras.txt            PINHOLE (one camera when all views share K)
//! <out>/<scene>/sparse/images.txt             ids from 1, POINTS2D of the sparse points
//! <out>/<scene>/sparse/points3D.txt           surface points sampled on a pixel grid, with colours and tracks
//! <out>/<scene>/depth_gt/0000.pfm ...         ground-truth depth (0 = no surface)
//! ```
//!
//! `depth_gt/` is this project's addition, not part of COLMAP's layout. The
//! views are a BlendedMVS-like cluster looking at one region, in an
//! arbitrary global scale (a reconstruction's unit is arbitrary too).

use std::path::Path;

use rand::Rng;
use std::sync::Arc;

use crate::texture::Photo;

use crate::rig::cluster;
use crate::scene::{build_scene, SceneKind};
use crate::{draw_scale, render_view, split_of, Files, SynthConfig, SynthDataset, SynthScene};
use ramdepth_data::error::Result;
use ramdepth_data::formats::colmap::{write_colmap_text, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, Point2D};
use ramdepth_data::formats::pfm::write_pfm;
use ramdepth_data::formats::raster::{to_u8, write_png};
use ramdepth_data::geometry::{project, transform_point};
use ramdepth_data::sample::ViewId;

/// Sparse points sampled per image axis (before visibility).
const POINT_GRID: usize = 16;

pub(super) fn generate(config: &SynthConfig, photos: &[Arc<Photo>], range: (f64, f64), rng: &mut impl Rng) -> Vec<SynthScene> {
    (0..config.scenes)
        .map(|i| {
            let rig = cluster(config.rig, config.views, config.width, config.height, config.kind == SceneKind::GroundBoxes, config.spread, rng);
            let (cams, centres) = (&rig.cameras, rig.cameras.iter().map(|c| c.centre()).collect::<Vec<_>>());
            let scene = build_scene(config.kind, &centres, &rig.focus, rig.ground, photos, rng);
            let scale = draw_scale(range, rng);
            let views = cams.iter().enumerate().map(|(v, c)| render_view(&scene, c, scale, config.supersample, ViewId::new(v))).collect();
            SynthScene { name: format!("scene{i:03}"), split: split_of(i, config.scenes), scale, views, pairs: Vec::new(), low_res_depth: Vec::new() }
        })
        .collect()
}

/// File stem of view `v`.
pub fn stem(v: usize) -> String {
    format!("{v:04}")
}

/// The COLMAP model of a scene: cameras, images and sparse points sampled
/// from every view's depth, each observed in every view where its depth
/// agrees with that view's ground truth (1 %).
pub fn model(scene: &SynthScene) -> ColmapModel {
    let first = &scene.views[0].camera;
    let shared = scene.views.iter().all(|v| v.camera.k == first.k && (v.camera.width, v.camera.height) == (first.width, first.height));
    let camera_id = |v: usize| if shared { 1 } else { v as u32 + 1 };
    let cameras: Vec<ColmapCamera> = if shared {
        vec![ColmapCamera::from_pinhole_k(1, first.width, first.height, &first.k)]
    } else {
        scene.views.iter().enumerate().map(|(v, s)| ColmapCamera::from_pinhole_k(v as u32 + 1, s.camera.width, s.camera.height, &s.camera.k)).collect()
    };
    let mut images: Vec<ColmapImage> =
        scene.views.iter().enumerate().map(|(v, s)| ColmapImage::from_extrinsic(v as u32 + 1, camera_id(v), format!("{}.png", stem(v)), &s.camera.e)).collect();
    let mut points = Vec::new();
    for (v, view) in scene.views.iter().enumerate() {
        let cam = &view.camera;
        let (w, h) = (cam.width, cam.height);
        let (k_inv, origin) = (cam.k_inv(), cam.centre());
        for gy in 0..POINT_GRID {
            for gx in 0..POINT_GRID {
                let (x, y) = ((2 * gx + 1) * w / (2 * POINT_GRID), (2 * gy + 1) * h / (2 * POINT_GRID));
                let d = f64::from(view.depth[y * w + x]);
                if d <= 0.0 {
                    continue;
                }
                let ray = cam.ray(&k_inv, x as f64, y as f64);
                let xyz: [f64; 3] = std::array::from_fn(|i| origin[i] + d * ray[i]);
                let id = points.len() as u64 + 1;
                let mut track = Vec::new();
                for (j, other) in scene.views.iter().enumerate() {
                    let p = transform_point(&other.camera.e, xyz);
                    let Some((u, vv)) = project(&other.camera.k, p) else { continue };
                    let (ur, vr) = (u.round(), vv.round());
                    if ur < 0.0 || vr < 0.0 || ur >= other.camera.width as f64 || vr >= other.camera.height as f64 {
                        continue;
                    }
                    let z = f64::from(other.depth[vr as usize * other.camera.width + ur as usize]);
                    if j != v && (z <= 0.0 || (z - p[2]).abs() > 0.01 * p[2]) {
                        continue;
                    }
                    // POINTS2D are in COLMAP's pixel convention (+0.5).
                    track.push((j as u32 + 1, images[j].points2d.len() as u32));
                    images[j].points2d.push(Point2D { xy: [u + 0.5, vv + 0.5], point3d_id: Some(id) });
                }
                let plane = w * h;
                let rgb = [0, 1, 2].map(|c| to_u8(view.image.data[c * plane + y * w + x]));
                points.push(ColmapPoint { id, xyz, rgb, error: 0.0, track });
            }
        }
    }
    ColmapModel { cameras, images, points }
}

pub(super) fn write(dataset: &SynthDataset, out: &Path, files: &mut Files) -> Result<()> {
    for scene in &dataset.scenes {
        let dir = out.join(&scene.name);
        for (v, view) in scene.views.iter().enumerate() {
            files.add(write_png(&dir.join("images").join(format!("{}.png", stem(v))), &view.image, false))?;
            files.add(write_pfm(&dir.join("depth_gt").join(format!("{}.pfm", stem(v))), view.camera.width, view.camera.height, &view.depth))?;
        }
        write_colmap_text(&dir.join("sparse"), &model(scene))?;
        files.0 += 3;
    }
    Ok(())
}
