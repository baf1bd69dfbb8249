//! The scene reader of `ramdepth predict` ([`ColmapScene`]) on synthetic
//! COLMAP models (text and binary), transforms.json files and posed video
//! folders, and on hand-written ones: cameras, images and depth read back as
//! written, undistortion, source selection and the errors of each input.

use std::path::Path;

use ramdepth_data::error::DataError;
use ramdepth_data::formats::colmap::{undistort_depth, undistort_image, write_colmap_text, CameraModel, ColmapCamera, ColmapImage, ColmapModel, ModelFormat};
use ramdepth_data::formats::pfm::read_pfm;
use ramdepth_data::formats::posed_video::{K_TXT, POSES_TXT};
use ramdepth_data::formats::raster::{read_image, to_u8, write_png};
use ramdepth_data::formats::transforms_json::TRANSFORMS_JSON;
use ramdepth_data::geometry::{backproject, invert_rigid, project, transform_point, IDENTITY4};
use ramdepth_data::{ColmapScene, DepthMap, Image, SceneInput, SizeFit, ViewSelectionOptions};
use ramdepth_synth::{generate, write, Format, SynthConfig};

fn small() -> SynthConfig {
    SynthConfig { scenes: 1, views: 5, width: 48, height: 36, supersample: 1, ..SynthConfig::default() }
}

#[test]
fn colmap_synthetic_scene_round_trips_cameras_and_images() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::Colmap, &small()).unwrap();
    write(&data, dir.path()).unwrap();
    let synth = &data.scenes[0];
    let root = dir.path().join(&synth.name);
    let scene = ColmapScene::open(&root, &root.join("images")).unwrap();
    assert_eq!(scene.model_dir(), root.join("sparse"));
    assert_eq!(scene.name(), synth.name);
    assert_eq!(scene.len(), 5);
    assert!(!scene.model().points.is_empty());
    for (v, s) in scene.views().iter().zip(&synth.views) {
        for r in 0..3 {
            for c in 0..3 {
                assert!((v.k[r][c] - s.camera.k[r][c]).abs() < 1e-9, "K {:?} vs {:?}", v.k, s.camera.k);
            }
        }
        for r in 0..4 {
            for c in 0..4 {
                assert!((v.extrinsic[r][c] - s.camera.e[r][c]).abs() < 1e-9, "E {:?} vs {:?}", v.extrinsic, s.camera.e);
            }
        }
        assert_eq!((v.width, v.height), (48, 36));
    }
    let img = scene.load_image(2).unwrap();
    let expected: Vec<f32> = synth.views[2].image.data.iter().map(|&x| f32::from(to_u8(x)) / 255.0).collect();
    assert_eq!(img.data, expected);
    // A sample for the existing pipeline.
    let sample = scene.sample(1, &[0, 3]).unwrap();
    sample.check().unwrap();
    assert_eq!(sample.depth.valid_count(), 0);
    assert_eq!(sample.extrinsics[2], scene.views()[3].extrinsic);
    assert_eq!(sample.id.to_string(), format!("colmap/{}/2 [1 4]", synth.name));
    assert!(scene.sample(1, &[1]).is_err());
    assert!(scene.sample(9, &[0]).unwrap_err().to_string().contains("out of range"));
    // Sparse points are on the surfaces: each projects into an image that
    // observes it at its ground-truth depth.
    let first = &scene.model().points[0];
    let (im, _) = first.track[0];
    let v = scene.views().iter().position(|v| v.image_id == im).unwrap();
    let p = transform_point(&scene.views()[v].extrinsic, first.xyz);
    let (u, vv) = project(&scene.views()[v].k, p).unwrap();
    let gt = &synth.views[v].depth;
    let z = f64::from(gt[(vv.round() as usize) * 48 + u.round() as usize]);
    assert!((z - p[2]).abs() < 1e-3 * z, "{z} vs {}", p[2]);
}

/// Relative differences between view A's ground truth reprojected into
/// B and B's ground truth there (bilinear), for A's pixels landing in B;
/// `shift` moves B's principal point (to show the test can fail).
fn reprojection_errors(scene: &ColmapScene, root: &Path, a: usize, b: usize, shift: f64) -> Vec<f64> {
    let depth = |i: usize| {
        let stem = Path::new(&scene.views()[i].name).file_stem().unwrap().to_string_lossy().into_owned();
        let pfm = read_pfm(&root.join("depth_gt").join(format!("{stem}.pfm"))).unwrap();
        DepthMap::from_raw(pfm.width, pfm.height, pfm.data)
    };
    let (da, db) = (depth(a), depth(b));
    let (va, vb) = (&scene.views()[a], &scene.views()[b]);
    let mut kb = vb.k;
    kb[0][2] += shift;
    kb[1][2] += shift;
    let (k_inv, to_b) = (ramdepth_data::geometry::invert3(&va.k).unwrap(), ramdepth_data::geometry::mul4(&vb.extrinsic, &invert_rigid(&va.extrinsic)));
    let mut errors = Vec::new();
    for y in 0..va.height {
        for x in 0..va.width {
            let i = y * va.width + x;
            if !da.valid[i] {
                continue;
            }
            let p = transform_point(&to_b, backproject(&k_inv, x as f64, y as f64, f64::from(da.values[i])));
            let Some((u, v)) = project(&kb, p) else { continue };
            if let Some(zb) = ramdepth_data::sample::sample_depth(&db, u, v) {
                errors.push((zb - p[2]) / p[2]);
            }
        }
    }
    errors
}

#[test]
fn colmap_ground_truth_depth_of_one_view_agrees_with_another_after_reprojection() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::Colmap, &SynthConfig { width: 64, height: 48, ..small() }).unwrap();
    write(&data, dir.path()).unwrap();
    let root = dir.path().join(&data.scenes[0].name);
    let scene = ColmapScene::open(&root, &root.join("images")).unwrap();
    let b = scene.select_sources(0, &ViewSelectionOptions::default())[0].index;
    let errors = reprojection_errors(&scene, &root, 0, b, 0.0);
    let n = errors.len() as f64;
    let agree = errors.iter().filter(|e| e.abs() < 0.01).count() as f64;
    // Where B's surface is nearer, A's point is hidden in B; a point
    // clearly in front of B's surface would be a geometry error (only
    // depth edges, where the bilinear read mixes surfaces, give some).
    let in_front = errors.iter().filter(|e| **e > 0.01).count() as f64;
    let mut abs: Vec<f64> = errors.iter().map(|e| e.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let median = abs[abs.len() / 2];
    let shifted = {
        let mut s: Vec<f64> = reprojection_errors(&scene, &root, 0, b, 0.5).iter().map(|e| e.abs()).collect();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    // Seen: 2694 landed, 1938 agree, 309 in front, median 4.5e-5, shifted 4.5e-3.
    assert!(n > 1000.0, "{n}");
    assert!(agree > 0.6 * n && in_front < 0.15 * n, "{agree} agree, {in_front} in front of {n}");
    // Half a pixel of principal point (COLMAP's vs this crate's pixel
    // centre) is visible: the convention is right.
    assert!(median < 2e-4 && shifted > 10.0 * median, "median {median:e}, half-pixel shift {shifted:e}");
}

#[test]
fn colmap_scene_selects_overlapping_sources_best_first() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::Colmap, &small()).unwrap();
    write(&data, dir.path()).unwrap();
    let root = dir.path().join(&data.scenes[0].name);
    let scene = ColmapScene::open(&root.join("sparse"), &root.join("images")).unwrap();
    for r in 0..scene.len() {
        let ranked = scene.select_sources(r, &ViewSelectionOptions::default());
        assert!(!ranked.is_empty() && ranked.iter().all(|s| s.index != r && s.score > 0.0));
        assert!(ranked.windows(2).all(|w| w[0].score >= w[1].score));
        assert!(!scene.points_seen_by(r).is_empty());
    }
}

fn one_view_model(dir: &Path, camera: ColmapCamera, name: &str) {
    let image = ColmapImage::from_extrinsic(1, camera.id, name, &IDENTITY4);
    write_colmap_text(dir, &ColmapModel { cameras: vec![camera], images: vec![image], points: vec![] }).unwrap();
}

fn ramp(w: usize, h: usize) -> Image {
    let mut img = Image::zeros(w, h);
    for y in 0..h {
        for x in 0..w {
            *img.at_mut(0, x, y) = x as f32 / w as f32;
            *img.at_mut(1, x, y) = y as f32 / h as f32;
            *img.at_mut(2, x, y) = 0.5;
        }
    }
    img
}

#[test]
fn colmap_missing_image_and_wrong_size_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let cam = ColmapCamera { id: 3, model: CameraModel::Pinhole, width: 40, height: 30, params: vec![30.0, 30.0, 20.0, 15.0] };
    one_view_model(&dir.path().join("sparse/0"), cam, "sub/a.png");
    let scene = ColmapScene::open(dir.path(), &dir.path().join("images")).unwrap();
    assert_eq!(scene.model_dir(), dir.path().join("sparse/0"));
    let missing = dir.path().join("images/sub/a.png");
    assert!(matches!(scene.load_image(0), Err(DataError::MissingFile { path }) if path == missing));
    write_png(&missing, &ramp(41, 30), false).unwrap();
    let msg = scene.load_image(0).unwrap_err().to_string();
    assert!(msg.contains("a.png") && msg.contains("41×30") && msg.contains("40×30") && msg.contains("camera 3"), "{msg}");
    write_png(&missing, &ramp(40, 30), false).unwrap();
    assert_eq!(scene.load_image(0).unwrap().width, 40);
    // No source overlaps a lone view.
    assert!(scene.select_sources(0, &ViewSelectionOptions::default()).is_empty());
}

#[test]
fn colmap_distorted_images_are_undistorted_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let cam = ColmapCamera { id: 1, model: CameraModel::SimpleRadial, width: 40, height: 30, params: vec![30.0, 20.0, 15.0, -0.1] };
    one_view_model(dir.path(), cam.clone(), "a.png");
    write_png(&dir.path().join("images/a.png"), &ramp(40, 30), false).unwrap();
    let scene = ColmapScene::open(dir.path(), &dir.path().join("images")).unwrap();
    let raw = read_image(&dir.path().join("images/a.png")).unwrap();
    let img = scene.load_image(0).unwrap();
    assert_eq!(img, undistort_image(&cam, &raw));
    assert_ne!(img, raw);
    assert_eq!(scene.views()[0].k, [[30.0, 0.0, 19.5], [0.0, 30.0, 14.5], [0.0, 0.0, 1.0]]);
}

#[test]
fn colmap_binary_model_of_the_synthetic_scene_loads_as_the_text_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::Colmap, &small()).unwrap();
    write(&data, dir.path()).unwrap();
    let root = dir.path().join(&data.scenes[0].name);
    let text = ColmapScene::open(&root, &root.join("images")).unwrap();
    assert_eq!(text.model_format(), Some(ModelFormat::Text));
    // The same scene with only a binary model (COLMAP's default output).
    let bin_root = dir.path().join("binary");
    ramdepth_data::formats::colmap_binary::write_colmap_binary(&bin_root.join("sparse/0"), &ramdepth_synth::colmap::model(&data.scenes[0])).unwrap();
    let binary = ColmapScene::open(&bin_root, &root.join("images")).unwrap();
    assert_eq!((binary.model_format(), binary.model_dir()), (Some(ModelFormat::Binary), bin_root.join("sparse/0").as_path()));
    assert_eq!(binary.model(), text.model());
    assert_eq!(binary.views(), text.views());
    assert_eq!(binary.load_image(1).unwrap(), text.load_image(1).unwrap());
    // Where one folder holds both, the text model is read.
    let mut other = text.model().clone();
    other.points.clear();
    ramdepth_data::formats::colmap_binary::write_colmap_binary(&root.join("sparse"), &other).unwrap();
    let both = ColmapScene::open(&root, &root.join("images")).unwrap();
    assert_eq!((both.model_format(), both.model()), (Some(ModelFormat::Text), text.model()));
    // A binary camera file's size error names that file.
    let mut small_cam = other.clone();
    small_cam.cameras[0].width -= 1;
    ramdepth_data::formats::colmap_binary::write_colmap_binary(&bin_root, &small_cam).unwrap();
    let msg = ColmapScene::open(&bin_root, &root.join("images")).unwrap().load_image(0).unwrap_err().to_string();
    assert!(msg.contains("cameras.bin") && msg.contains("47×36"), "{msg}");
}

/// The inputs with depth, written from one rendered scene: cameras,
/// images and depth read back as rendered.
#[test]
fn nerfstudio_and_posed_video_scenes_read_back_their_cameras_images_and_depth() {
    for format in [Format::Nerfstudio, Format::PosedVideo] {
        let dir = tempfile::tempdir().unwrap();
        let data = generate(format, &small()).unwrap();
        write(&data, dir.path()).unwrap();
        let synth = &data.scenes[0];
        let scene = ColmapScene::detect(&dir.path().join(&synth.name), None).unwrap();
        let expected = if format == Format::Nerfstudio { SceneInput::Transforms } else { SceneInput::PosedVideo };
        assert_eq!((scene.input(), scene.len(), scene.name()), (expected, 5, synth.name.as_str()), "{format:?}");
        for (i, (v, s)) in scene.views().iter().zip(&synth.views).enumerate() {
            for (a, b) in v.k.iter().flatten().zip(s.camera.k.iter().flatten()) {
                assert!((a - b).abs() < 1e-9, "{format:?} view {i}: K {:?} vs {:?}", v.k, s.camera.k);
            }
            for (a, b) in v.extrinsic.iter().flatten().zip(s.camera.e.iter().flatten()) {
                assert!((a - b).abs() < 1e-9, "{format:?} view {i}: E {:?} vs {:?}", v.extrinsic, s.camera.e);
            }
            let depth = scene.load_depth(i).unwrap().unwrap();
            let mut compared = 0;
            for (d, g) in depth.values.iter().zip(&s.depth) {
                if *g > 0.0 && *g < 65.0 {
                    assert!((d - g).abs() <= 5.1e-4, "{format:?} view {i}: depth {d} vs {g}");
                    compared += 1;
                }
            }
            assert!(compared > 48 * 36 / 2, "{format:?} view {i}: {compared} pixels");
        }
        let img = scene.load_image(2).unwrap();
        let expected: Vec<f32> = synth.views[2].image.data.iter().map(|&x| f32::from(to_u8(x)) / 255.0).collect();
        assert_eq!(img.data, expected);
        let sample = scene.sample(1, &[0, 3]).unwrap();
        sample.check().unwrap();
        let kind = if format == Format::Nerfstudio { "nerfstudio" } else { "posed-video" };
        assert_eq!(sample.id.to_string(), format!("{kind}/{}/2 [1 4]", synth.name));
        assert!(!scene.select_sources(0, &ViewSelectionOptions::default()).is_empty());
    }
}

#[test]
fn sources_of_another_size_are_cropped_or_padded_when_close_and_resized_otherwise() {
    assert_eq!(SizeFit::between((1000, 659), (1000, 659)), SizeFit::Same);
    assert_eq!(SizeFit::between((1000, 662), (1000, 656)), SizeFit::Window);
    assert_eq!(SizeFit::between((996, 650), (1000, 656)), SizeFit::Window);
    assert_eq!(SizeFit::between((640, 480), (1000, 656)), SizeFit::Resize);
    let k = [[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]];
    let (img, kw) = SizeFit::Window.image(&ramp(40, 30), &k, (42, 29));
    assert_eq!((img.width, img.height, kw), (42, 29, k));
    assert_eq!((img.at(0, 39, 0), img.at(0, 41, 0)), (ramp(40, 30).at(0, 39, 0), ramp(40, 30).at(0, 39, 0)));
    let (img, kr) = SizeFit::Resize.image(&ramp(40, 30), &k, (80, 60));
    assert_eq!((img.width, img.height, kr[0][0], kr[1][2]), (80, 60, 100.0, 30.0));

    // Undistorted images a few pixels apart: each sample has its
    // reference's size, the sources' K unchanged.
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::ColmapUndistorted, &small()).unwrap();
    write(&data, dir.path()).unwrap();
    let root = dir.path().join(&data.scenes[0].name);
    let scene = ColmapScene::detect(&root, None).unwrap();
    let sizes: std::collections::BTreeSet<_> = scene.views().iter().map(|v| (v.width, v.height)).collect();
    assert!(sizes.len() > 1, "{sizes:?}");
    assert_eq!(scene.model().cameras.len(), 5);
    for r in 0..scene.len() {
        let others: Vec<usize> = (0..scene.len()).filter(|&s| s != r).collect();
        let sample = scene.sample(r, &others).unwrap();
        sample.check().unwrap();
        assert_eq!((sample.width(), sample.height()), (scene.views()[r].width, scene.views()[r].height));
        for (j, &s) in others.iter().enumerate() {
            assert_ne!(scene.size_fit(s, r), SizeFit::Resize);
            assert_eq!(sample.intrinsics[j + 1], scene.views()[s].k);
        }
    }
    // The rendered depth of each cropped view still reprojects onto the others.
    let b = scene.select_sources(0, &ViewSelectionOptions::default())[0].index;
    let errors = reprojection_errors(&scene, &root, 0, b, 0.0);
    let agree = errors.iter().filter(|e| e.abs() < 0.01).count();
    assert!(agree > errors.len() / 2, "{agree} of {}", errors.len());
}

#[test]
fn detect_tells_the_inputs_apart_and_lists_what_it_looked_for() {
    let dir = tempfile::tempdir().unwrap();
    let msg = ColmapScene::detect(dir.path(), None).unwrap_err().to_string();
    for looked_for in ["transforms.json", "K.txt with poses.txt", "cameras.txt", "images.bin", "sparse/0/"] {
        assert!(msg.contains(looked_for), "{msg}");
    }
    assert!(matches!(ColmapScene::detect(&dir.path().join("none"), None), Err(DataError::MissingFile { .. })));
    std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
    assert!(ColmapScene::detect(&dir.path().join("notes.txt"), None).unwrap_err().to_string().contains("not a transforms.json"));
    // A COLMAP model without an images folder.
    let cam = ColmapCamera { id: 1, model: CameraModel::Pinhole, width: 40, height: 30, params: vec![30.0, 30.0, 20.0, 15.0] };
    one_view_model(&dir.path().join("sparse"), cam, "a.png");
    assert!(ColmapScene::detect(dir.path(), None).unwrap_err().to_string().contains("no images folder"));
    std::fs::create_dir(dir.path().join("images")).unwrap();
    assert_eq!(ColmapScene::detect(dir.path(), None).unwrap().input(), SceneInput::Colmap(ModelFormat::Text));
    // A transforms.json is preferred, and takes no images folder.
    std::fs::write(dir.path().join(TRANSFORMS_JSON), "{ \"frames\": 1 }").unwrap();
    let msg = ColmapScene::detect(dir.path(), None).unwrap_err().to_string();
    assert!(msg.contains("transforms.json") && msg.contains("`frames`: expected an array"), "{msg}");
    let msg = ColmapScene::detect(dir.path(), Some(Path::new("imgs"))).unwrap_err().to_string();
    assert!(msg.contains("only taken with a COLMAP model"), "{msg}");
}

#[test]
fn transforms_paths_without_extension_and_sizes_from_the_image_header() {
    let dir = tempfile::tempdir().unwrap();
    write_png(&dir.path().join("train/r_0.png"), &ramp(40, 30), false).unwrap();
    let gl = "[[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]";
    let json = dir.path().join("transforms_train.json");
    let text = format!("{{ \"camera_angle_x\": 0.9, \"frames\": [ {{ \"file_path\": \"./train/r_0\", \"transform_matrix\": {gl} }} ] }}");
    std::fs::write(&json, &text).unwrap();
    let scene = ColmapScene::detect(&json, None).unwrap();
    let v = &scene.views()[0];
    assert_eq!((v.name.as_str(), v.width, v.height), ("train/r_0.png", 40, 30));
    assert!((v.k[0][0] - 20.0 / 0.45f64.tan()).abs() < 1e-9 && v.k[0][2] == 19.5);
    // The camera sits at z = 2 looking down −z: the world origin is 2 in front.
    assert!((transform_point(&v.extrinsic, [0.0, 0.0, 0.0])[2] - 2.0).abs() < 1e-12);
    assert_eq!(scene.load_image(0).unwrap().width, 40);
    assert!(scene.load_depth(0).unwrap().is_none());
    std::fs::write(&json, text.replace("r_0", "r_1")).unwrap();
    let msg = ColmapScene::detect(&json, None).unwrap_err().to_string();
    assert!(msg.contains("`frames[0].file_path`: no image") && msg.contains("r_1"), "{msg}");
    // A size in the file that is not the image's is named on load.
    std::fs::write(&json, text.replace("\"camera_angle_x\": 0.9", "\"fl_x\": 30, \"w\": 41, \"h\": 30")).unwrap();
    let msg = ColmapScene::detect(&json, None).unwrap().load_image(0).unwrap_err().to_string();
    assert!(msg.contains("r_0.png") && msg.contains("40×30") && msg.contains("`frames[0]` of") && msg.contains("41×30"), "{msg}");
}

#[test]
fn posed_video_frames_and_poses_must_pair_up_and_lost_tracking_is_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(Format::PosedVideo, &small()).unwrap();
    write(&data, dir.path()).unwrap();
    let root = dir.path().join(&data.scenes[0].name);
    let poses = std::fs::read_to_string(root.join(POSES_TXT)).unwrap();
    let mut lines: Vec<String> = poses.lines().map(String::from).collect();
    lines[1] = "-inf ".repeat(16);
    std::fs::write(root.join(POSES_TXT), lines.join("\n")).unwrap();
    let scene = ColmapScene::detect(&root, None).unwrap();
    assert_eq!((scene.len(), scene.unposed()), (4, 1));
    assert_eq!(scene.views().iter().map(|v| v.image_id).collect::<Vec<_>>(), vec![1, 3, 4, 5]);
    let dataset = ramdepth_data::datasets::PosedDataset::from_scene(scene, 2).unwrap();
    assert_eq!(dataset.dropped().count(ramdepth_data::datasets::DropReason::NonFinitePose), 1);
    std::fs::write(root.join(POSES_TXT), lines[..3].join("\n")).unwrap();
    let msg = ColmapScene::detect(&root, None).unwrap_err().to_string();
    assert!(msg.contains("poses.txt") && msg.contains("3 pose(s) for 5 frame(s)"), "{msg}");
    assert!(msg.contains("000003.png (frame 4) is the first without one"), "names the first frame without a pose: {msg}");
    std::fs::write(root.join(POSES_TXT), format!("{}\n{}\n", poses.trim_end(), lines[0])).unwrap();
    let msg = ColmapScene::detect(&root, None).unwrap_err().to_string();
    assert!(msg.contains("6 pose(s) for 5 frame(s)") && msg.contains("line 6 on has no frame"), "{msg}");
    std::fs::write(root.join(POSES_TXT), poses).unwrap();
    ramdepth_data::formats::raster::write_png_u16(&root.join("depth/000002.png"), 4, 3, &[1; 12]).unwrap();
    let scene = ColmapScene::detect(&root, None).unwrap();
    assert!(matches!(scene.load_depth(2), Err(DataError::SizeMismatch { depth_size: (4, 3), image_size: (48, 36), .. })));
    std::fs::remove_file(root.join(K_TXT)).unwrap();
    assert!(ColmapScene::detect(&root, None).unwrap_err().to_string().contains("no posed photos found"));
}

/// Depth files of a transforms.json in each format read, times
/// `depth_unit_scale_factor`; a distorted frame's depth undistorted.
#[test]
fn transforms_depth_files_in_every_format_read_with_their_unit() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (40, 30);
    let truth: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect();
    let stored: Vec<f32> = truth.iter().map(|d| d * 1000.0).collect();
    for n in 0..5 {
        write_png(&dir.path().join(format!("{n}.png")), &ramp(w, h), false).unwrap();
    }
    let millimetres: Vec<u16> = stored.iter().map(|&d| d as u16).collect();
    ramdepth_data::formats::raster::write_png_u16(&dir.path().join("d0.png"), w, h, &millimetres).unwrap();
    ramdepth_data::formats::npy::write_npy_f32(&dir.path().join("d1.npy"), &[h, w], &stored).unwrap();
    ramdepth_data::formats::exr::write_exr_depth(&dir.path().join("d2.exr"), w, h, &stored).unwrap();
    ramdepth_data::formats::pfm::write_pfm(&dir.path().join("d3.pfm"), w, h, &stored).unwrap();
    ramdepth_data::formats::pfm::write_pfm(&dir.path().join("d4.pfm"), w, h, &stored).unwrap();
    let gl = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
    let frame = |n: usize, extra: &str| format!("{{ \"file_path\": \"{n}.png\", \"depth_file_path\": \"d{n}{extra}, \"transform_matrix\": {gl} }}");
    let frames = [frame(0, ".png\""), frame(1, ".npy\""), frame(2, ".exr\""), frame(3, ".pfm\""), frame(4, ".pfm\", \"k1\": -0.1")];
    let json = dir.path().join(TRANSFORMS_JSON);
    std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"frames\": [{}] }}", frames.join(", "))).unwrap();
    let scene = ColmapScene::detect(dir.path(), None).unwrap();
    for i in 0..4 {
        let d = scene.load_depth(i).unwrap().unwrap();
        assert_eq!(d.valid_count(), w * h, "depth file {i}");
        for (a, b) in d.values.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-5, "depth file {i}: {a} vs {b}");
        }
    }
    let distorted = scene.load_depth(4).unwrap().unwrap();
    assert_eq!(scene.colmap_camera(4).model, CameraModel::OpenCv);
    assert_eq!(distorted, undistort_depth(scene.colmap_camera(4), &scene.load_depth(3).unwrap().unwrap()));
    assert_ne!(distorted.values, truth);
    // Other units, and file types that are no depth.
    std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"depth_unit_scale_factor\": 1e-4, \"frames\": [{}] }}", frames[0])).unwrap();
    let d = ColmapScene::detect(dir.path(), None).unwrap().load_depth(0).unwrap().unwrap();
    assert!((d.values[1] - truth[1] / 10.0).abs() < 1e-6, "{} vs {}", d.values[1], truth[1] / 10.0);
    std::fs::write(&json, format!("{{ \"fl_x\": 30, \"w\": 40, \"h\": 30, \"frames\": [{}] }}", frame(0, ".tiff\""))).unwrap();
    let msg = ColmapScene::detect(dir.path(), None).unwrap().load_depth(0).unwrap_err().to_string();
    assert!(msg.contains("d0.tiff") && msg.contains("unknown depth file type `.tiff`"), "{msg}");
}
