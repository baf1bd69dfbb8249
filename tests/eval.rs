//! `eval` end to end on generated data in each dataset's layout: the
//! protocol's sources and iterations, its unit, per-scene rows and the JSON
//! and CSV files; the stereo protocol in disparity pixels.

use std::path::Path;

use burn::tensor::Device;
use ramdepth_apps::eval::{run_eval, EvalConfig};
use ramdepth_data::{write_dataset, Format, SynthConfig};
use ramdepth_model::RamDepthConfig;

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
}
