//! BlendedMVS layout: writer → loader round trip, protocol, geometry.

use crate::common::*;
use ramdepth_data::datasets::blendedmvs::TEST_SCANS;
use ramdepth_data::formats::pair::{read_pair, write_pair};
use ramdepth_data::{BlendedMvs, BlendedMvsOptions, DataError, Format, MultiViewDataset, Split};

#[test]
fn round_trip_gives_back_the_scene() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::BlendedMvs, &small(2, 6, 96, 72), dir.path());
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    assert_eq!(ds.len(), 12, "every view has ≥ 4 ranked sources");
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).expect("scan written");
        // Sources are the top 4 of pair.txt, in score order.
        let pair = scene.pairs.iter().find(|p| p.reference == s.id.reference.index).unwrap();
        let want: Vec<usize> = pair.sources[..4].iter().map(|p| p.0).collect();
        assert_eq!(s.id.sources.iter().map(|v| v.index).collect::<Vec<_>>(), want);
        let views: Vec<_> = std::iter::once(s.id.reference).chain(s.id.sources.iter().copied()).collect();
        let images: Vec<_> = std::iter::once(&s.reference).chain(&s.sources).collect();
        for (n, v) in views.iter().enumerate() {
            let truth = &scene.views[v.index];
            // JPEG is lossy: compared loosely (the real images are JPEG too).
            let err = mean_abs_diff(images[n], &truth.image);
            assert!(err < 0.04, "{}: view {} JPEG error {err}", s.id, v.index);
            assert_eq!(s.intrinsics[n], truth.camera.k, "K exact through the text file");
            assert_eq!(s.extrinsics[n], truth.camera.e, "E exact through the text file");
        }
        let truth = &scene.views[s.id.reference.index];
        assert_eq!(s.depth, expected_depth(96, 72, &truth.depth, |_| true), "PFM depth exact, 0 = invalid");
        assert!(s.depth.valid_count() > 0);
        assert_eq!(s.scale, 1.0);
    }
}

#[test]
fn geometry_is_consistent_through_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::BlendedMvs, &small(2, 5, 128, 96), dir.path());
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    let all = check_dataset(&ds, 1, 1, "blendedmvs");
    assert!(all.len() >= 8);
    // The check is sharp: a transposed rotation or a swapped reference fails it.
    assert!(passes_after(&ds, 0, 1, 1, |_| ()));
    assert!(!passes_after(&ds, 0, 1, 1, |s| s.extrinsics = s.extrinsics.iter().map(transpose_rotation).collect()));
    assert!(!passes_after(&ds, 0, 1, 1, |s| s.extrinsics.swap(0, 1)));
}

#[test]
fn references_with_too_few_sources_are_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::BlendedMvs, &small(1, 6, 48, 36), dir.path());
    let scan = &data.scenes[0].name;
    let pair_path = dir.path().join(scan).join("cams").join("pair.txt");
    let mut pairs = read_pair(&pair_path).unwrap();
    pairs[2].sources.truncate(3);
    write_pair(&pair_path, &pairs).unwrap();
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    assert_eq!(ds.len(), 5);
    assert!((0..5).all(|i| ds.sample_id(i).reference.index != pairs[2].reference));
    // With 3 sources it is back.
    let opts = BlendedMvsOptions { num_sources: 3, ..BlendedMvsOptions::new(dir.path(), Split::All) };
    assert_eq!(BlendedMvs::open(opts).unwrap().len(), 6);
}

#[test]
fn split_lists_including_crlf_validation_list() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::BlendedMvs, &small(4, 5, 32, 24), dir.path());
    let raw = std::fs::read_to_string(dir.path().join("validation_list.txt")).unwrap();
    assert!(raw.contains("\r\n"), "the written validation list has CRLF endings like the real one");
    let scans = |split: Split| {
        let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), split)).unwrap();
        let mut s: Vec<String> = (0..ds.len()).map(|i| ds.sample_id(i).scene).collect();
        s.dedup();
        s
    };
    let names: Vec<String> = data.scenes.iter().map(|s| s.name.clone()).collect();
    assert_eq!(scans(Split::Train), names[..2].to_vec());
    assert_eq!(scans(Split::Val), names[2..].to_vec());
    assert_eq!(scans(Split::Scenes(vec![names[1].clone()])), vec![names[1].clone()]);
    // RAMDepth's 7 test scans are not in a synthetic root: all named.
    match BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::Test)) {
        Err(DataError::MissingScenes { missing, split, .. }) => {
            assert_eq!(split, "test");
            assert_eq!(missing, TEST_SCANS.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        }
        other => panic!("expected missing scenes, got {other:?}"),
    }
}

#[test]
fn masked_images_option_reads_the_masked_files() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::BlendedMvs, &SynthConfig { kind: SceneKind::GroundBoxes, ..small(1, 5, 48, 36) }, dir.path());
    let plain = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap().sample(0).unwrap();
    let opts = BlendedMvsOptions { masked_images: true, ..BlendedMvsOptions::new(dir.path(), Split::All) };
    let masked = BlendedMvs::open(opts).unwrap().sample(0).unwrap();
    // Sky has no depth: black in the masked image only.
    let n = 48 * 36;
    let sky: Vec<usize> = (0..n).filter(|&i| !plain.depth.valid[i]).collect();
    assert!(!sky.is_empty(), "a ground-boxes view shows sky");
    let dark = |img: &ramdepth_data::Image, i: usize| (0..3).map(|c| img.data[c * n + i]).sum::<f32>() < 0.15;
    let dark_masked = sky.iter().filter(|&&i| dark(&masked.reference, i)).count();
    let dark_plain = sky.iter().filter(|&&i| dark(&plain.reference, i)).count();
    assert!(dark_masked * 10 > sky.len() * 8 && dark_plain * 10 < sky.len(), "{dark_masked} {dark_plain} of {}", sky.len());
}

use ramdepth_data::{SceneKind, SynthConfig};

#[test]
fn ground_ring_sources_are_one_ring_side_away_in_every_sample() {
    use ramdepth_data::synth::camera::RING_SIDE;
    use ramdepth_data::{Rig, SceneKind};
    let dir = tempfile::tempdir().unwrap();
    let config = ramdepth_data::SynthConfig { kind: SceneKind::GroundBoxes, rig: Rig::GroundRing, ..small(3, 6, 64, 48) };
    let data = write(Format::BlendedMvs, &config, dir.path());
    let mut options = BlendedMvsOptions::new(dir.path(), Split::All);
    options.num_sources = 2;
    let ds = BlendedMvs::open(options).unwrap();
    assert_eq!(ds.len(), 18);
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let scale = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap().scale;
        for k in 1..3 {
            // ‖t‖ of T_src_from_ref is the distance between the centres.
            let t = ramdepth_data::geometry::relative_pose(&s.extrinsics[0], &s.extrinsics[k]);
            let baseline = (0..3).map(|r| t[r][3] * t[r][3]).sum::<f64>().sqrt();
            assert!((baseline / scale - RING_SIDE).abs() < 1e-6 * RING_SIDE, "{} source {k}: baseline {baseline} at scale {scale}", s.id);
        }
    }
    check_dataset(&ds, 1, 1, "blendedmvs ground ring");
    // A ring stands on ground-boxes only.
    let room = ramdepth_data::SynthConfig { rig: Rig::GroundRing, ..small(1, 3, 32, 24) };
    let e = ramdepth_data::generate(Format::BlendedMvs, &room).unwrap_err().to_string();
    assert!(e.contains("ground-ring") && e.contains("ground-boxes"), "{e}");
}

#[test]
fn ground_track_sources_lie_to_the_right_one_and_two_steps_away() {
    use ramdepth_data::synth::camera::TRACK_STEP;
    use ramdepth_data::{Rig, SceneKind};
    let dir = tempfile::tempdir().unwrap();
    let config = ramdepth_data::SynthConfig { kind: SceneKind::GroundBoxes, rig: Rig::GroundTrack, ..small(2, 5, 64, 48) };
    let data = write(Format::BlendedMvs, &config, dir.path());
    let mut options = BlendedMvsOptions::new(dir.path(), Split::All);
    options.num_sources = 2;
    let ds = BlendedMvs::open(options).unwrap();
    // Of 5 views on a line, the last two have fewer than two on their right.
    assert_eq!(ds.len(), 2 * 3);
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let scale = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap().scale;
        for k in 1..3 {
            // A source to the right sees the reference's points shifted
            // left: its centre is at +x in the reference frame, so t_x < 0.
            let t = ramdepth_data::geometry::relative_pose(&s.extrinsics[0], &s.extrinsics[k]);
            let baseline = (0..3).map(|r| t[r][3] * t[r][3]).sum::<f64>().sqrt();
            assert!((baseline / scale - k as f64 * TRACK_STEP).abs() < 1e-3 * TRACK_STEP, "{} source {k}: baseline {baseline} at scale {scale}", s.id);
            assert!(t[0][3] < -0.99 * baseline, "{} source {k}: t = ({}, {}, {})", s.id, t[0][3], t[1][3], t[2][3]);
        }
    }
    check_dataset(&ds, 1, 1, "blendedmvs ground track");
    let room = ramdepth_data::SynthConfig { rig: Rig::GroundTrack, ..small(1, 3, 32, 24) };
    let e = ramdepth_data::generate(Format::BlendedMvs, &room).unwrap_err().to_string();
    assert!(e.contains("ground-track") && e.contains("ground-boxes"), "{e}");
}
