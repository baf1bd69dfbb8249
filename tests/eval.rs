//! `eval` end to end on generated data in each dataset's layout: the
//! protocol's sources and iterations, its unit, per-scene rows and the JSON
//! and CSV files; the stereo protocol in disparity pixels.

use std::path::Path;

use burn::tensor::Device;
use ramdepth_apps::eval::{report_table, run_eval, EvalConfig, MetricsSet, IMAGES_LOG};
use ramdepth_data::datasets::keyframe_sources;
use ramdepth_data::geometry::Mat4;
use ramdepth_data::{MultiViewDataset, PosedDataset, SourceRule};
use ramdepth_model::RamDepthConfig;
use ramdepth_synth::{write_dataset, Format, SynthConfig};

fn config(kind: &str, root: &Path, out: &Path, extra: &str) -> EvalConfig {
    let text = format!(
        "name = \"{kind}\"\noutput_dir = \"{}\"\n[data]\nkind = \"{kind}\"\nroot = \"{}\"\nsplit = \"all\"\nsources = 2\nmax_samples = 4\n{extra}\n",
        out.display(),
        root.display()
    );
    EvalConfig::from_toml(&text, Path::new("eval.toml")).unwrap()
}

#[test]
fn every_layout_evaluates_with_its_protocol() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let model = RamDepthConfig::tiny().init(&device);
    let synth = SynthConfig { scenes: 2, views: 5, width: 80, height: 64, ..SynthConfig::default() };
    let cases = [
        (Format::BlendedMvs, "blendedmvs", "", "scene units", 2),
        (Format::Dtu, "dtu", "", "mm", 2),
        (Format::TartanAir, "tartanair", "normalize_poses = false", "m", 2),
        (Format::UnrealStereo4k, "unreal", "", "m", 2),
        (Format::UnrealStereo4k, "unreal", "protocol = \"stereo\"", "disparity px", 1),
        // Posed photos with depth files, as a capture app or ScanNet writes them.
        (Format::PosedVideo, "posed", "", "m", 2),
        (Format::Nerfstudio, "posed", "", "m", 2),
    ];
    for (format, kind, extra, unit, sources) in cases {
        let root = dir.path().join(format.name());
        if !root.exists() {
            write_dataset(format, &synth, &root).unwrap();
        }
        let out = dir.path().join("out").join(format!("{}{}", format.name(), extra.len()));
        let cfg = config(kind, &root, &out, extra);
        assert_eq!((cfg.unit(), cfg.sources(), cfg.iterations()), (unit, sources, if sources == 1 { 40 } else { 20 }));
        let report = run_eval(&cfg, &model, Path::new("untrained"), true).unwrap();
        assert_eq!(report.images.len(), 4, "{kind} {extra}");
        let overall = report.overall.as_ref().unwrap_or_else(|| panic!("{kind}: no valid pixel at all"));
        assert!(overall.mae.is_finite() && overall.mae > 0.0 && overall.pixels > 0, "{kind}: {overall:?}");
        assert!(!report.scenes.is_empty());
        let oracle = report.oracle_constant.as_ref().expect("the oracle-constant reference");
        assert!(oracle.images == overall.images && oracle.rel_mae > 0.0 && oracle.rel_mae < 1.0, "{kind}: {oracle:?}");
        let csv = std::fs::read_to_string(cfg.run_dir().join("metrics.csv")).unwrap();
        assert_eq!(csv.lines().filter(|l| l.starts_with("image,")).count(), 4);
        assert_eq!(csv.lines().filter(|l| l.starts_with("scene,")).count(), report.scenes.len());
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(cfg.run_dir().join("metrics.json")).unwrap()).unwrap();
        assert_eq!(json["unit"], unit);
        assert_eq!(json["iterations"], cfg.iterations());
    }
}

#[test]
fn stereo_metrics_are_in_disparity_pixels() {
    // An untrained model predicts near-zero depth, i.e. huge disparity
    // (fx·B / 0.1): the disparity error dwarfs the depth error in metres.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("unreal");
    write_dataset(Format::UnrealStereo4k, &SynthConfig { scenes: 1, views: 3, width: 80, height: 64, ..SynthConfig::default() }, &root).unwrap();
    let model = RamDepthConfig::tiny().init(&Device::flex());
    let depth =
        run_eval(&config("unreal", &root, &dir.path().join("a"), "protocol = \"stereo\"\nnormalize_poses = false"), &model, Path::new("m"), true).unwrap();
    let cfg = config("unreal", &root, &dir.path().join("b"), "protocol = \"stereo\"\nnormalize_poses = false");
    let ds = cfg.open().unwrap();
    let sample = ds.sample(0).unwrap();
    let fx = sample.intrinsics[0][0][0];
    let baseline = sample.poses()[0][0][3].abs();
    let max_disp = (fx * baseline / 0.1) as f64;
    let deepest = sample.depth.values.iter().fold(0.0f32, |a, &b| a.max(b)) as f64;
    let m = depth.overall.unwrap();
    // In metres the error of a near-zero prediction is below the deepest point.
    assert!(m.mae > deepest && m.mae <= max_disp, "stereo MAE {} should be in disparity pixels (deepest {deepest} m, ≤ {max_disp} px)", m.mae);
}

#[test]
fn a_posed_dataset_takes_scene_names_or_all_and_refuses_list_names() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("video");
    write_dataset(Format::PosedVideo, &SynthConfig { scenes: 2, views: 5, width: 80, height: 64, ..SynthConfig::default() }, &root).unwrap();
    let scene = std::fs::read_dir(&root).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).min().unwrap();
    let open = |split: &str| {
        let mut cfg = config("posed", &root, dir.path(), "");
        cfg.data.split = split.to_string();
        cfg.open()
    };
    let all = open("all").unwrap();
    let one = open(&scene).unwrap();
    assert!(!one.is_empty() && one.len() < all.len(), "one scene of two: {} of {}", one.len(), all.len());
    for list in ["train", "val", "test"] {
        let e = open(list).err().unwrap_or_else(|| panic!("split `{list}` accepted"));
        let text = ramdepth_train::error::one_line(&e);
        assert!(text.contains(&format!("no `{list}` list")) && text.contains("video"), "{text}");
    }
    // Training takes scenes by name too: one trained on, the other
    // validated on. Posed photos have no evaluation protocol whose scenes
    // a validation split could leak into, so none is refused.
    let other = std::fs::read_dir(&root).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).max().unwrap();
    let mut run = ramdepth_tests::training_config(dir.path(), &root, "posed", 1, 1);
    (run.data.kind, run.data.generate, run.data.train_split, run.data.val_split) =
        (ramdepth_train::config::DatasetKind::Posed, None, scene.clone(), other.clone());
    let (train, val) = ramdepth_train::data::open_splits(&run.data).unwrap();
    let scenes = |d: &dyn MultiViewDataset| ramdepth_train::data::scene_names(d);
    assert_eq!((scenes(&*train), scenes(&*val)), (vec![scene], vec![other]));
}

#[test]
fn posed_video_by_the_keyframe_rule_with_the_benchmark_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("video");
    write_dataset(Format::PosedVideo, &SynthConfig { scenes: 2, views: 6, width: 80, height: 64, ..SynthConfig::default() }, &root).unwrap();
    let model = RamDepthConfig::tiny().init(&Device::flex());
    let rule = "sources_rule = \"keyframes\"";
    let cfg = config("posed", &root, &dir.path().join("a"), rule);
    assert_eq!(cfg.metrics(), MetricsSet::Mvd, "the benchmark metrics by default for posed photos");
    let SourceRule::Keyframes { distance } = cfg.source_rule() else { panic!("{:?}", cfg.source_rule()) };

    // The sources are previous frames that pass the rule, as the dataset
    // opened by hand with the same rule chooses them.
    let ds = cfg.open().unwrap();
    let by_hand = PosedDataset::open_with(&root, 2, cfg.source_rule()).unwrap();
    assert_eq!(ds.len(), by_hand.len());
    assert!(!ds.is_empty() && ds.drop_report().total() > 0, "the first frames of each video have too few keyframes: {}", ds.drop_report());
    for i in 0..by_hand.len() {
        let (scene, r, sources) = by_hand.views_of(i);
        let extrinsics: Vec<Mat4> = scene.views().iter().map(|v| v.extrinsic).collect();
        assert_eq!(sources, keyframe_sources(&extrinsics, r, 2, distance));
        let mut newer = r;
        for &s in sources {
            assert!(s < newer, "sources are previous frames, newest first");
            assert!(ramdepth_data::datasets::pose_distance(&extrinsics[newer], &extrinsics[s]).0 >= distance);
            newer = s;
        }
        assert_eq!(ds.sample_id(i), by_hand.sample_id(i));
    }

    let report = run_eval(&cfg, &model, Path::new("untrained"), true).unwrap();
    assert!(report.sources_rule.starts_with("keyframes"), "{}", report.sources_rule);
    assert!(report.left_out.contains("previous keyframes"), "{}", report.left_out);
    let relative = report.relative.as_ref().expect("the benchmark metrics");
    let overall = relative.overall.as_ref().expect("valid pixels");
    assert_eq!(overall.images, report.images.len());
    let oracle = relative.oracle_constant.as_ref().expect("the oracle-constant row");
    assert_eq!(oracle.images, overall.images);
    assert!(oracle.raw.abs_rel > 0.0 && oracle.raw.abs_rel < 1.0, "{oracle:?}");
    for m in [overall, oracle] {
        for e in [&m.raw, &m.median_scaled] {
            assert!(e.abs_rel.is_finite() && e.sq_rel.is_finite() && e.rmse.is_finite() && e.abs_rel >= 0.0, "{m:?}");
            assert!((0.0..=1.0).contains(&e.delta_1_25) && (0.0..=e.delta_1_25).contains(&e.inlier_1_03), "{m:?}");
        }
        assert!(m.scale.is_finite() && m.scale > 0.0);
    }
    assert_eq!(relative.scenes.len(), report.scenes.len());
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(cfg.run_dir().join("metrics.json")).unwrap()).unwrap();
    assert_eq!(json["metrics"], "mvd");
    assert!(json["sources_rule"].as_str().unwrap().starts_with("keyframes"));
    assert!(json["relative"]["overall"]["median_scaled"]["inlier_1_03"].is_number());
    let csv = std::fs::read_to_string(cfg.run_dir().join("metrics.csv")).unwrap();
    assert!(csv.lines().next().unwrap().contains("med_abs_rel"));
    let log = std::fs::read_to_string(cfg.run_dir().join(IMAGES_LOG)).unwrap();
    assert_eq!(log.lines().count(), report.images.len());
    assert!(log.lines().all(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["relative"]["median_scaled"]["abs_rel"].is_number()));
    assert!(report_table(&report).contains("Robust MVD"));

    // A prediction that is the truth times a constant is perfect once median-scaled.
    let gt = ds.sample(0).unwrap().depth.values;
    let pred: Vec<f32> = gt.iter().map(|g| g * 3.7).collect();
    let m = ramdepth_train::metrics::relative_metrics(&pred, &gt).unwrap();
    assert!(m.median_scaled.abs_rel < 1e-6 && m.median_scaled.inlier_1_03 == 1.0 && m.raw.delta_1_25 == 0.0, "{m:?}");
    assert!((m.scale - 1.0 / 3.7).abs() < 1e-6);

    // The foreign-sources control, the same rows.
    let mut foreign = config("posed", &root, &dir.path().join("b"), rule);
    foreign.data.foreign_sources = true;
    let control = run_eval(&foreign, &model, Path::new("untrained"), true).unwrap();
    assert!(control.foreign_sources && control.relative.as_ref().unwrap().overall.is_some());
    assert!(report_table(&control).contains("overall (foreign sources)"));
}

#[test]
fn a_bad_protocol_value_is_refused_naming_the_key() {
    let text = |extra: &str| format!("name = \"v\"\n[data]\nkind = \"posed\"\nroot = \"x\"\n{extra}\n");
    for (extra, key) in [("sources_rule = \"closest\"", "sources_rule"), ("metrics = \"nyu\"", "metrics"), ("keyframe_distance = 0.1", "keyframe_distance")] {
        let e = EvalConfig::from_toml(&text(extra), Path::new("video.toml")).unwrap_err();
        let e = ramdepth_train::error::one_line(&e);
        assert!(e.contains(key) && e.contains("video.toml"), "{extra}: {e}");
    }
}
