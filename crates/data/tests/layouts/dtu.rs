//! DTU layouts: training (×4 cams, 1-based names, lights, quarter-size
//! depth) and test, round trip and geometry.

use crate::common::*;
use ramdepth_data::transforms::{resize_depth, resize_image};
use ramdepth_data::{DataError, Dtu, DtuLayout, DtuLight, DtuOptions, MultiViewDataset, QuarterDepth, Split};
use ramdepth_synth::dtu::dtu_light;
use ramdepth_synth::Format;

fn options(root: &std::path::Path) -> DtuOptions {
    DtuOptions { num_sources: 4, ..DtuOptions::new(root, Split::All) }
}

#[test]
fn training_layout_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::Dtu, &small(3, 6, 64, 48), dir.path());
    let names: Vec<_> = data.scenes.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["scan2", "scan3", "scan1"], "train, val, test scans from the real lists");
    assert!(dir.path().join("Rectified/scan2_train/rect_001_3_r5000.png").is_file(), "1-based image names");
    assert!(dir.path().join("Depths/scan2_train/depth_map_0000.pfm").is_file());
    let ds = Dtu::open(options(dir.path())).unwrap();
    assert_eq!(ds.len(), 3 * 6);
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        assert_eq!(s.id.light, Some(3));
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap();
        let views: Vec<_> = std::iter::once(s.id.reference).chain(s.id.sources.iter().copied()).collect();
        let images: Vec<_> = std::iter::once(&s.reference).chain(&s.sources).collect();
        for (n, v) in views.iter().enumerate() {
            let truth = &scene.views[v.index];
            assert_eq!(*images[n], quantised(&dtu_light(&truth.image, 3)), "PNG exact to 8 bits, light 3");
            assert_eq!(s.intrinsics[n], truth.camera.k, "quarter-size cam × 4 = the image's K");
            assert_eq!(s.extrinsics[n], truth.camera.e);
        }
        // Depth: the 16×12 map nearest-upsampled; pixel (4x, 4y) is exact.
        let low = &scene.low_res_depth[s.id.reference.index];
        let quarter = expected_depth(16, 12, &low.depth, |_| true);
        assert_eq!(s.depth, resize_depth(&quarter, 64, 48));
        assert_eq!(s.depth.values[4 * 2 * 64 + 4 * 3], quarter.values[2 * 16 + 3]);
        assert!(quarter.valid_count() > 100);
    }
    // Depth in millimetres: the rig is 600 mm from the scene centre.
    let s = ds.sample(0).unwrap();
    let c = &s.extrinsics[0];
    let dist = (c[0][3].powi(2) + c[1][3].powi(2) + c[2][3].powi(2)).sqrt();
    assert!((dist - 600.0).abs() < 1e-6, "{dist}");
}

#[test]
fn quarter_depth_can_downsample_images_instead() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::Dtu, &small(1, 5, 64, 48), dir.path());
    let opts = DtuOptions { quarter_depth: QuarterDepth::DownsampleImages, ..options(dir.path()) };
    let ds = Dtu::open(opts).unwrap();
    let s = ds.sample(0).unwrap();
    let scene = &data.scenes[0];
    assert_eq!((s.width(), s.height()), (16, 12));
    let low = &scene.low_res_depth[s.id.reference.index];
    assert_eq!(s.intrinsics[0], low.camera.k, "K of the 16×12 maps, as in the file");
    assert_eq!(s.depth, expected_depth(16, 12, &low.depth, |_| true));
    let img = quantised(&dtu_light(&scene.views[s.id.reference.index].image, 3));
    assert_eq!(s.reference, resize_image(&img, 16, 12));
    assert_eq!(ds.view_depth(0, 1).unwrap().width, 16);
}

#[test]
fn all_lights_are_separate_samples() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::Dtu, &small(1, 5, 32, 24), dir.path());
    let ds = Dtu::open(DtuOptions { light: DtuLight::All, ..options(dir.path()) }).unwrap();
    assert_eq!(ds.len(), 5 * 7);
    let lights: Vec<_> = (0..7).map(|i| ds.sample_id(i).light.unwrap()).collect();
    assert_eq!(lights, (0..7).collect::<Vec<_>>());
    let s = ds.sample(6).unwrap();
    assert_eq!(s.reference, quantised(&dtu_light(&data.scenes[0].views[s.id.reference.index].image, 6)));
    assert!(matches!(Dtu::open(DtuOptions { light: DtuLight::Fixed(7), ..options(dir.path()) }), Err(DataError::Invalid(_))));
}

#[test]
fn test_layout_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::Dtu, &small(2, 5, 64, 48), dir.path());
    let opts = DtuOptions { layout: DtuLayout::Test, ..options(dir.path()) };
    let ds = Dtu::open(opts).unwrap();
    assert_eq!(ds.len(), 10);
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap();
        let truth = &scene.views[s.id.reference.index];
        assert!(mean_abs_diff(&s.reference, &truth.image) < 0.04, "JPEG, loosely");
        assert_eq!(s.intrinsics[0], truth.camera.k, "test cams hold K at the image size");
        assert_eq!(s.extrinsics[0], truth.camera.e);
        assert_eq!(s.id.light, None);
        assert_eq!(s.depth.valid_count(), 0, "the test download has no depth");
    }
}

#[test]
fn splits_use_the_real_scan_lists() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::Dtu, &small(3, 5, 32, 24), dir.path());
    let scenes = |split: Split| {
        let ds = Dtu::open(DtuOptions { split, ..options(dir.path()) }).unwrap();
        let mut v: Vec<_> = (0..ds.len()).map(|i| ds.sample_id(i).scene).collect();
        v.dedup();
        v
    };
    assert_eq!(scenes(Split::Scenes(vec!["scan3".into(), "1".into()])), ["scan3", "scan1"]);
    assert_eq!(scenes(Split::All), ["scan1", "scan2", "scan3"]);
    match Dtu::open(DtuOptions { split: Split::Val, ..options(dir.path()) }) {
        Err(DataError::MissingScenes { missing, .. }) => {
            assert_eq!(missing.len(), 17, "every val scan but scan3");
            assert!(missing.contains(&"scan5".to_string()) && !missing.contains(&"scan3".to_string()));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn geometry_is_consistent_through_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::Dtu, &small(1, 5, 128, 96), dir.path());
    // Upsampled quarter depth is exact at pixels (4x, 4y): check those.
    let ds = Dtu::open(options(dir.path())).unwrap();
    check_dataset(&ds, 4, 4, "dtu upsampled");
    // Forgetting the ×4 of the training cams fails the check.
    assert!(passes_after(&ds, 0, 4, 4, |_| ()));
    let quarter_k =
        |s: &mut ramdepth_data::MultiViewSample| s.intrinsics = s.intrinsics.iter().map(|k| ramdepth_data::geometry::scale_intrinsics(k, 0.25, 0.25)).collect();
    assert!(!passes_after(&ds, 0, 4, 4, quarter_k));
    let ds = Dtu::open(DtuOptions { quarter_depth: QuarterDepth::DownsampleImages, ..options(dir.path()) }).unwrap();
    check_dataset(&ds, 1, 1, "dtu quarter");
}
