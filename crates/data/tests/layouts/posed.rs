//! The posed-photo dataset ([`PosedDataset`]) on synthetic posed video
//! folders: a folder of scenes as one dataset, sources by pose overlap or by
//! the keyframe rule.

use ramdepth_data::datasets::posed::keyframe_sources;
use ramdepth_data::geometry::Mat4;
use ramdepth_data::{DropReason, MultiViewDataset, PosedDataset, SourceRule};
use ramdepth_synth::{write_dataset, Format, SynthConfig};

#[test]
fn a_folder_of_scenes_is_one_dataset_and_view_depth_is_the_sources() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { scenes: 2, views: 4, width: 32, height: 24, supersample: 1, ..SynthConfig::default() };
    write_dataset(Format::PosedVideo, &config, dir.path()).unwrap();
    std::fs::create_dir(dir.path().join("notes")).unwrap();
    let ds = PosedDataset::open(dir.path(), 2).unwrap();
    assert_eq!((ds.scenes().len(), ds.len()), (2, 8), "{}", ds.dropped());
    assert_eq!(ds.sample_id(5).scene, "scene001");
    let sample = ds.sample(5).unwrap();
    assert!(sample.depth.valid_count() > 0);
    let (scene, _, sources) = ds.views_of(5);
    assert_eq!(ds.view_depth(5, 1).unwrap(), scene.load_depth(sources[0]).unwrap().unwrap());
    // One scene alone, and a root holding none.
    assert_eq!(PosedDataset::open(&dir.path().join("scene000"), 2).unwrap().len(), 4);
    let msg = PosedDataset::open(&dir.path().join("notes"), 2).unwrap_err().to_string();
    assert!(msg.contains("no posed photos found"), "{msg}");
    assert!(PosedDataset::open(&dir.path().join("scene000"), 4).unwrap_err().to_string().contains("fewer than 4 overlapping views"));
}

#[test]
fn a_video_by_the_keyframe_rule_drops_frames_without_enough_keyframes() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { scenes: 1, views: 5, width: 32, height: 24, supersample: 1, ..SynthConfig::default() };
    write_dataset(Format::PosedVideo, &config, dir.path()).unwrap();
    let ds = PosedDataset::open_with(dir.path(), 2, SourceRule::Keyframes { distance: 1e-6 }).unwrap();
    assert_eq!(ds.len(), 3, "frames 0 and 1 have fewer than 2 previous frames: {}", ds.dropped());
    assert_eq!(ds.dropped().count(DropReason::FewKeyframes { wanted: 2 }), 2);
    let (scene, r, sources) = ds.views_of(0);
    assert_eq!((r, sources), (2, &[1usize, 0][..]));
    let extrinsics: Vec<Mat4> = scene.views().iter().map(|v| v.extrinsic).collect();
    for i in 0..ds.len() {
        let (_, r, sources) = ds.views_of(i);
        assert_eq!(sources, keyframe_sources(&extrinsics, r, 2, 1e-6));
        assert!(sources.iter().all(|&s| s < r));
    }
}
