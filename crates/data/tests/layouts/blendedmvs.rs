//! BlendedMVS layout: writer → loader round trip, protocol, geometry.

use crate::common::*;
use ramdepth_data::datasets::blendedmvs::TEST_SCANS;
use ramdepth_data::formats::pair::{read_pair, write_pair};
use ramdepth_data::{BlendedMvs, BlendedMvsOptions, DataError, DropReason, MultiViewDataset, Split};
use ramdepth_synth::Format;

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

use ramdepth_synth::{SceneKind, SynthConfig};

/// A small ground-boxes dataset on `rig` (scenes × views), opened with two
/// sources: its number of samples and, per sample, each source's translation of
/// `T_src_from_ref` divided by the scene's scale (‖t‖ is the distance
/// between the centres). Also checks the rig on room scenes is refused.
#[allow(clippy::type_complexity)]
fn rig_samples(rig: ramdepth_synth::Rig, scenes: usize, views: usize, name: &str) -> (usize, Vec<(String, [[f64; 3]; 2])>) {
    let dir = tempfile::tempdir().unwrap();
    let config = ramdepth_synth::SynthConfig { kind: SceneKind::GroundBoxes, rig, ..small(scenes, views, 64, 48) };
    let data = write(Format::BlendedMvs, &config, dir.path());
    let mut options = BlendedMvsOptions::new(dir.path(), Split::All);
    options.num_sources = 2;
    let ds = BlendedMvs::open(options).unwrap();
    let translations = (0..ds.len())
        .map(|i| {
            let s = ds.sample(i).unwrap();
            let scale = data.scenes.iter().find(|sc| sc.name == s.id.scene).unwrap().scale;
            let t = |k: usize| {
                let t = ramdepth_data::geometry::relative_pose(&s.extrinsics[0], &s.extrinsics[k]);
                [0, 1, 2].map(|r| t[r][3] / scale)
            };
            (s.id.to_string(), [t(1), t(2)])
        })
        .collect();
    check_dataset(&ds, 1, 1, name);
    let room = ramdepth_synth::SynthConfig { rig, ..small(1, 3, 32, 24) };
    let e = ramdepth_synth::generate(Format::BlendedMvs, &room).unwrap_err().to_string();
    assert!(e.contains(name) && e.contains("ground-boxes"), "{e}");
    (ds.len(), translations)
}

fn norm(t: [f64; 3]) -> f64 {
    t.iter().map(|v| v * v).sum::<f64>().sqrt()
}

#[test]
fn ground_ring_sources_are_one_ring_side_away_in_every_sample() {
    use ramdepth_synth::rig::RING_SIDE;
    let (len, samples) = rig_samples(ramdepth_synth::Rig::GroundRing, 3, 6, "ground-ring");
    assert_eq!(len, 18);
    for (id, t) in samples {
        for (k, t) in t.into_iter().enumerate() {
            assert!((norm(t) - RING_SIDE).abs() < 1e-6 * RING_SIDE, "{id} source {k}: baseline {}", norm(t));
        }
    }
}

#[test]
fn ground_track_sources_lie_to_the_right_one_and_two_steps_away() {
    use ramdepth_synth::rig::TRACK_STEP;
    let (len, samples) = rig_samples(ramdepth_synth::Rig::GroundTrack, 2, 5, "ground-track");
    // Of 5 views on a line, the last two have fewer than two on their right.
    assert_eq!(len, 2 * 3);
    for (id, t) in samples {
        for (k, t) in t.into_iter().enumerate() {
            let baseline = norm(t);
            assert!((baseline - (k + 1) as f64 * TRACK_STEP).abs() < 1e-3 * TRACK_STEP, "{id} source {k}: baseline {baseline}");
            // A source to the right sees the reference's points shifted
            // left: its centre is at +x in the reference frame, so t_x < 0.
            assert!(t[0] < -0.99 * baseline, "{id} source {k}: t = {t:?}");
        }
    }
}

#[test]
fn dropped_references_are_counted_and_an_empty_split_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::BlendedMvs, &small(1, 6, 48, 36), dir.path());
    let pair_path = dir.path().join(&data.scenes[0].name).join("cams").join("pair.txt");
    let mut pairs = read_pair(&pair_path).unwrap();
    pairs[2].sources.truncate(3);
    pairs[4].sources.clear();
    write_pair(&pair_path, &pairs).unwrap();
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    let few = DropReason::FewPairSources { wanted: 4 };
    assert_eq!((ds.len(), ds.dropped().count(few), ds.dropped().total()), (4, 2, 2));
    assert_eq!(ds.dropped().to_string(), "2 reference(s) with fewer than 4 sources in pair.txt");
    // The same report through the trait (what the trainer holds).
    let shared: std::sync::Arc<dyn MultiViewDataset> = std::sync::Arc::new(ds);
    assert_eq!(shared.drop_report().dropped, vec![(few, 2)]);
    // Nothing left: the error says why.
    let opts = BlendedMvsOptions { num_sources: 10, ..BlendedMvsOptions::new(dir.path(), Split::All) };
    match BlendedMvs::open(opts) {
        Err(e @ DataError::EmptySplit { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("split `all` of BlendedMVS") && msg.contains("6 reference(s) with fewer than 10 sources in pair.txt"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    // A full split drops nothing.
    write(Format::BlendedMvs, &small(1, 6, 48, 36), dir.path());
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    assert!(ds.dropped().is_empty() && ds.dropped().to_string() == "nothing dropped");
}
