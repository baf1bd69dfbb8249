//! TartanAir layout: NED poses, fixed camera, previous frames, 100 m limit.

use crate::common::*;
use ramdepth_data::datasets::tartanair::{tartanair_intrinsics, MAX_DEPTH};
use ramdepth_data::geometry::{mul4, Mat4};
use ramdepth_data::{DataError, DropReason, MultiViewDataset, Split, TartanAir, TartanAirOptions, ViewId};
use ramdepth_synth::tartanair::trajectory_name;
use ramdepth_synth::{Format, SceneKind, SynthConfig};

#[test]
fn round_trip_gives_back_the_scene() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::TartanAir, &small(2, 7, 64, 48), dir.path());
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    assert_eq!(ds.len(), 2 * 3, "frames 4, 5, 6 of each trajectory");
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let r = s.id.reference.index;
        assert_eq!(s.id.sources, (1..=4).map(|k| ViewId::new(r - k)).collect::<Vec<_>>(), "sources t−1 … t−4");
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap();
        let frames: Vec<usize> = (0..=4).map(|k| r - k).collect();
        let images: Vec<_> = std::iter::once(&s.reference).chain(&s.sources).collect();
        for (n, &f) in frames.iter().enumerate() {
            let truth = &scene.views[f];
            assert_eq!(*images[n], quantised(&truth.image), "PNG exact to 8 bits");
            assert_eq!(s.intrinsics[n], tartanair_intrinsics(64, 48));
            assert_eq!(s.intrinsics[n], truth.camera.k);
            assert!(max_diff4(&s.extrinsics[n], &truth.camera.e) < 1e-9, "E through NED quaternions");
        }
        let truth = &scene.views[r];
        assert_eq!(s.depth, expected_depth(64, 48, &truth.depth, |d| d <= MAX_DEPTH));
    }
}

#[test]
fn max_depth_and_sky_are_invalid() {
    let dir = tempfile::tempdir().unwrap();
    // Boxes under a sky, scaled up so part of the ground lies beyond 100 m.
    let config = SynthConfig { kind: SceneKind::GroundBoxes, scale_range: Some((40.0, 40.0)), ..small(1, 5, 48, 36) };
    let data = write(Format::TartanAir, &config, dir.path());
    let truth = &data.scenes[0].views[4].depth;
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    let s = ds.sample(0).unwrap();
    let far = truth.iter().filter(|&&d| d > MAX_DEPTH).count();
    let sky = truth.iter().filter(|&&d| d == 0.0).count();
    assert!(far > 0 && sky > 0, "the scene has far ground ({far}) and sky ({sky})");
    assert_eq!(s.depth.valid_count(), truth.iter().filter(|&&d| d > 0.0 && d <= MAX_DEPTH).count());
    assert!(s.depth.values.iter().all(|&d| d <= MAX_DEPTH));
    // Without the limit the sky, a finite 10 km as in TartanAir, is valid:
    // the limit is what removes it.
    let keep = TartanAir::open(TartanAirOptions { max_depth: None, ..TartanAirOptions::new(dir.path(), Split::All) }).unwrap();
    assert_eq!(keep.sample(0).unwrap().depth.valid_count(), 48 * 36);
}

#[test]
fn geometry_is_consistent_through_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::TartanAir, &small(2, 6, 128, 96), dir.path());
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    check_dataset(&ds, 1, 1, "tartanair");
    // Skipping the NED → camera axes change (E = P⁻¹ instead of
    // (T·P·Tᵀ)⁻¹, i.e. Tᵀ·E·T) fails the check, as does a transposed pose.
    let t: Mat4 = [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let tt: Mat4 = std::array::from_fn(|r| std::array::from_fn(|c| t[c][r]));
    assert!(passes_after(&ds, 0, 1, 1, |_| ()));
    assert!(!passes_after(&ds, 0, 1, 1, |s| s.extrinsics = s.extrinsics.iter().map(|e| mul4(&mul4(&tt, e), &t)).collect()));
    assert!(!passes_after(&ds, 0, 1, 1, |s| s.extrinsics = s.extrinsics.iter().map(transpose_rotation).collect()));
}

#[test]
fn splits_and_names() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::TartanAir, &small(2, 5, 32, 24), dir.path());
    let name = trajectory_name(SceneKind::Room, 1);
    assert_eq!(name, "synthroom/Easy/P001");
    let one = TartanAir::open(TartanAirOptions::new(dir.path(), Split::Scenes(vec!["synthroom-Easy-P001".into()]))).unwrap();
    assert_eq!((one.len(), one.sample_id(0).scene), (1, name));
    assert_eq!(TartanAir::open(TartanAirOptions::new(dir.path(), Split::Train)).unwrap().len(), 2, "train = all but the test trajectories");
    match TartanAir::open(TartanAirOptions::new(dir.path(), Split::Test)) {
        Err(DataError::MissingScenes { missing, .. }) => assert_eq!(missing.len(), 32),
        other => panic!("{other:?}"),
    }
    assert!(matches!(TartanAir::open(TartanAirOptions::new(dir.path(), Split::Val)), Err(DataError::Invalid(_))));
    let fewer = TartanAirOptions { num_sources: 2, ..TartanAirOptions::new(dir.path(), Split::All) };
    assert_eq!(TartanAir::open(fewer).unwrap().len(), 2 * 3);
}

#[test]
fn frames_without_a_pose_line_are_refused_and_an_empty_split_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::TartanAir, &small(1, 8, 32, 24), dir.path());
    let poses = dir.path().join(&data.scenes[0].name).join("pose_left.txt");
    let text = std::fs::read_to_string(&poses).unwrap();
    let keep = |n: usize| text.lines().take(n).map(|l| format!("{l}\n")).collect::<String>();
    // 8 images, 6 pose lines: frames 6 and 7 have no pose, and the file is
    // refused naming the first of them.
    std::fs::write(&poses, keep(6)).unwrap();
    match TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)) {
        Err(e @ DataError::Format { .. }) => {
            let msg = e.to_string();
            assert!(msg.starts_with(&poses.display().to_string()), "{msg}");
            assert!(msg.contains("6 pose line(s), but image_left/000006_left.png has no pose (line 7 is missing; 2 image(s) without one)"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    // Every frame posed but none with 8 predecessors: nothing left, and the
    // error says why.
    std::fs::write(&poses, keep(8)).unwrap();
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    assert_eq!(ds.len(), 4);
    assert_eq!(ds.dropped().count(DropReason::FewPreviousFrames { wanted: 4 }), 4);
    assert_eq!(ds.drop_report(), *ds.dropped());
    assert_eq!(ds.dropped().to_string(), "4 frame(s) with fewer than 4 previous frames");
    match TartanAir::open(TartanAirOptions { num_sources: 8, ..TartanAirOptions::new(dir.path(), Split::All) }) {
        Err(e @ DataError::EmptySplit { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("TartanAir") && msg.contains("8 frame(s) with fewer than 8 previous frames"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
}
