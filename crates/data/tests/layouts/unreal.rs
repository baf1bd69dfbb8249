//! UnrealStereo4K layout: video and stereo protocols, npy and quarter PNG
//! disparity, padding, intrinsics options.

use crate::common::*;
use ramdepth_data::formats::unreal::{depth_from_png_disparity, encode_png_disparity};
use ramdepth_data::{DataError, DropReason, MultiViewDataset, Split, UnrealDisparity, UnrealIntrinsics, UnrealOptions, UnrealProtocol, UnrealStereo4k, ViewId};
use ramdepth_synth::unreal::BASELINE;
use ramdepth_synth::{Format, SynthConfig};

const VIDEO: UnrealProtocol = UnrealProtocol::Video { successor: false };

#[test]
fn video_and_stereo_round_trip_with_npy_disparity() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::UnrealStereo4k, &small(2, 6, 64, 48), dir.path());
    let video = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, VIDEO)).unwrap();
    assert_eq!(video.len(), 2 * 2, "frames 4 and 5 have 4 predecessors");
    for i in 0..video.len() {
        let s = video.sample(i).unwrap();
        let r = s.id.reference.index;
        assert_eq!(s.id.sources, (1..=4).map(|k| ViewId::new(r - k)).collect::<Vec<_>>());
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap();
        let view = |v: ViewId| scene.views.iter().find(|x| x.id == v).unwrap();
        let images: Vec<_> = std::iter::once(&s.reference).chain(&s.sources).collect();
        for (n, v) in std::iter::once(s.id.reference).chain(s.id.sources.iter().copied()).enumerate() {
            assert_eq!(*images[n], quantised(&view(v).image), "RGBA PNG, alpha dropped");
            assert_eq!(s.intrinsics[n], view(v).camera.k);
            assert_eq!(s.extrinsics[n], view(v).camera.e);
        }
        // Depth = fx·B/disp through an f32 disparity: f32 rounding only.
        let truth = &view(s.id.reference).depth;
        for (p, (&d, &t)) in s.depth.values.iter().zip(truth).enumerate() {
            assert_eq!(s.depth.valid[p], t > 0.0);
            assert!((d - t).abs() <= 1e-5 * t, "pixel {p}: {d} vs {t}");
        }
    }
    let stereo = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo)).unwrap();
    assert_eq!(stereo.len(), 12);
    let s = stereo.sample(3).unwrap();
    assert_eq!(s.id.sources, vec![ViewId { index: s.id.reference.index, camera: 1 }]);
    let pose = s.poses()[0];
    let scale = data.scenes[0].scale;
    assert!((pose[0][3] + BASELINE * scale).abs() < 1e-9, "right camera is B to the right: t = (−B, 0, 0)");
    assert!(pose[1][3].abs() < 1e-9 && pose[2][3].abs() < 1e-9);
    let right = UnrealStereo4k::open(UnrealOptions { camera: 1, ..UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo) }).unwrap();
    assert_eq!(right.sample_id(0).sources, vec![ViewId::new(0)]);
}

#[test]
fn stereo_baseline_range_varies_per_scene_and_depth_stays_exact() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { stereo_baseline: (0.2, 0.8), scale_range: Some((1.0, 1.0)), ..small(4, 2, 32, 24) };
    let data = write(Format::UnrealStereo4k, &config, dir.path());
    let stereo = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo)).unwrap();
    let mut baselines = Vec::new();
    for i in 0..stereo.len() {
        let s = stereo.sample(i).unwrap();
        let b = -s.poses()[0][0][3];
        assert!((0.2..=0.8).contains(&b), "{}: baseline {b} outside [0.2, 0.8]", s.id.scene);
        baselines.push(b);
        // The disparity files use the scene's own baseline: depth is exact.
        let scene = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap();
        let truth = &scene.views.iter().find(|v| v.id == s.id.reference).unwrap().depth;
        for (&d, &t) in s.depth.values.iter().zip(truth).filter(|(_, t)| **t > 0.0) {
            assert!((d - t).abs() <= 1e-5 * t, "{}: depth {d} vs {t}", s.id.scene);
        }
    }
    let (lo, hi) = baselines.iter().fold((f64::MAX, 0f64), |(a, b), &x| (a.min(x), b.max(x)));
    assert!(hi / lo > 1.3, "4 scenes drew baselines {baselines:?}: no spread");
}

#[test]
fn frame_lists_and_the_successor_option() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::UnrealStereo4k, &small(3, 6, 32, 24), dir.path());
    // Scene 00002 is the test scene: test.txt lists its 6 frames.
    let listed = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::Test, VIDEO)).unwrap();
    let refs: Vec<usize> = (0..listed.len()).map(|i| listed.sample_id(i).reference.index).collect();
    assert_eq!(refs, [4, 5]);
    assert!((0..listed.len()).all(|i| listed.sample_id(i).scene == "00002"));
    // RAMDepth's code targets the frame after each listed one.
    let four = dir.path().join("four.txt");
    std::fs::write(&four, "00002/Image0/00004.png\r\n").unwrap();
    let open = |successor| {
        let opts = UnrealOptions { split_file: Some(four.clone()), ..UnrealOptions::new(dir.path(), Split::Test, UnrealProtocol::Video { successor }) };
        UnrealStereo4k::open(opts).unwrap()
    };
    let (plain, succ) = (open(false), open(true));
    assert_eq!((plain.len(), plain.sample_id(0).reference.index), (1, 4));
    assert_eq!((succ.len(), succ.sample_id(0).reference.index), (1, 5), "listed 4 → reference 5");
    assert_eq!(succ.sample_id(0).sources, (1..=4).map(|k| ViewId::new(5 - k)).collect::<Vec<_>>());
    let custom = dir.path().join("mine.txt");
    std::fs::write(&custom, "00001 4\n").unwrap();
    let one = UnrealStereo4k::open(UnrealOptions { split_file: Some(custom), ..UnrealOptions::new(dir.path(), Split::Test, UnrealProtocol::Stereo) }).unwrap();
    assert_eq!((one.len(), one.sample_id(0).scene.as_str(), one.sample_id(0).reference.index), (1, "00001", 4));
    assert_eq!(UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::Scenes(vec!["0".into()]), UnrealProtocol::Stereo)).unwrap().len(), 6);
}

#[test]
fn quarter_png_copy_with_padding_and_synthetic_k() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { unreal_disparity: UnrealDisparity::QuarterPng, ..small(1, 5, 64, 44) };
    let data = write(Format::UnrealStereo4k, &config, dir.path());
    let file = std::fs::read_to_string(dir.path().join("00000/Extrinsics0/00004.txt")).unwrap();
    let fx_file: f64 = file.split_whitespace().next().unwrap().parse().unwrap();
    assert_eq!(fx_file, 4.0 * 32.0, "files hold K at 4× the image size, as the real 4K ones");
    let opts = UnrealOptions { disparity: UnrealDisparity::QuarterPng, ..UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo) };
    let ds = UnrealStereo4k::open(opts.clone()).unwrap();
    let s = ds.sample(4).unwrap();
    assert_eq!((s.width(), s.height()), (64, 48), "44 rows edge-padded to 48");
    let scene = &data.scenes[0];
    let truth = scene.views.iter().find(|v| v.id == s.id.reference).unwrap();
    assert_eq!(s.intrinsics[0], truth.camera.k, "file K × ¼");
    let q = quantised(&truth.image);
    for c in 0..3 {
        for x in 0..64 {
            assert_eq!(s.reference.at(c, x, 47), q.at(c, x, 43), "bottom rows repeat the last one");
        }
    }
    // Depth as RAMDepth computes it from the 1/256-px PNG; padded rows invalid.
    let fb = truth.camera.k[0][0] * BASELINE * scene.scale;
    let raw: Vec<u16> = truth.depth.iter().map(|&z| if z > 0.0 { encode_png_disparity((fb / f64::from(z)) as f32) } else { 0 }).collect();
    let want = depth_from_png_disparity(&raw, truth.camera.k[0][0], BASELINE * scene.scale);
    for p in 0..64 * 44 {
        let ok = want[p].is_finite();
        assert_eq!(s.depth.valid[p], ok, "pixel {p}");
        if ok {
            assert!((s.depth.values[p] - want[p]).abs() <= 1e-5 * want[p]);
            assert!((want[p] - truth.depth[p]).abs() <= 2e-3 * truth.depth[p] || want[p] < truth.depth[p], "clamped or quantised");
        }
    }
    assert!(s.depth.valid[64 * 44..].iter().all(|v| !v));
    // RAMDepth's synthetic K of the padded image.
    let syn = UnrealStereo4k::open(UnrealOptions { intrinsics: UnrealIntrinsics::RamDepthSynthetic, ..opts }).unwrap();
    assert_eq!(syn.sample(4).unwrap().intrinsics[1], [[32.0, 0.0, 32.0], [0.0, 24.0, 24.0], [0.0, 0.0, 1.0]]);
}

#[test]
fn geometry_is_consistent_through_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::UnrealStereo4k, &small(1, 6, 128, 96), dir.path());
    let video = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, VIDEO)).unwrap();
    check_dataset(&video, 1, 1, "unreal video");
    let stereo = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo)).unwrap();
    check_dataset(&stereo, 1, 1, "unreal stereo");
    // A baseline of the wrong sign (source on the other side) fails it.
    assert!(passes_after(&stereo, 0, 1, 1, |_| ()));
    assert!(!passes_after(&stereo, 0, 1, 1, |s| {
        let t = s.extrinsics[0][0][3] - s.extrinsics[1][0][3];
        s.extrinsics[1][0][3] += 2.0 * t;
    }));
}

#[test]
fn video_frames_without_enough_predecessors_are_counted() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::UnrealStereo4k, &small(1, 6, 32, 24), dir.path());
    let video = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, VIDEO)).unwrap();
    assert_eq!((video.len(), video.dropped().count(DropReason::FewPreviousFrames { wanted: 4 })), (2, 4));
    let next = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Video { successor: true })).unwrap();
    assert_eq!((next.dropped().count(DropReason::FewPreviousFrames { wanted: 4 }), next.dropped().count(DropReason::NoSuccessor)), (3, 1));
    let stereo = UnrealStereo4k::open(UnrealOptions::new(dir.path(), Split::All, UnrealProtocol::Stereo)).unwrap();
    assert!(stereo.dropped().is_empty() && stereo.len() == 6);
    let many = UnrealOptions { num_sources: 6, ..UnrealOptions::new(dir.path(), Split::All, VIDEO) };
    let msg = UnrealStereo4k::open(many).unwrap_err().to_string();
    assert!(msg.contains("UnrealStereo4K") && msg.contains("6 frame(s) with fewer than 6 previous frames"), "{msg}");
    assert!(matches!(
        UnrealStereo4k::open(UnrealOptions { num_sources: 6, ..UnrealOptions::new(dir.path(), Split::All, VIDEO) }),
        Err(DataError::EmptySplit { .. })
    ));
}
