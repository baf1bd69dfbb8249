//! Export and import of weights: interchange safetensors, burnpack and
//! PyTorch `.pth` give back the fixture model (parity tolerance 1e-4 of
//! tests/parity.rs) or, for a trained model, bit-identical predictions;
//! weights of another config are refused with the difference named.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use ramdepth_apps::interchange::{export, load_model, recorded_config};
use ramdepth_model::{RamDepth, RamDepthConfig};
use ramdepth_tests::{fixture_model, fixture_views, host, max_abs_error, state_dict, train_quietly, training_config, write_pth, Fixture};
use ramdepth_train::trainer::StartOptions;

const EVAL_TOL: f32 = 1e-4;

/// The fixture's final depth and scores from `model`, checked against it.
fn assert_matches_fixture(what: &str, model: &RamDepth, fx: &Fixture, device: &Device) {
    let iterations = fx.int("input.iters") as usize;
    let prediction = model.infer(&fixture_views(fx, device), iterations);
    let key = format!("eval.depth.{}", iterations - 1);
    let (expected, shape) = fx.array(&key);
    let err = max_abs_error(&prediction.depth(), &expected, &shape);
    assert!(err <= EVAL_TOL, "{what}: {key} differs by {err:.3e}");
    let (expected, shape) = fx.array("eval.scores");
    let err = max_abs_error(&prediction.scores, &expected, &shape);
    assert!(err <= EVAL_TOL, "{what}: eval.scores differs by {err:.3e}");
}

#[test]
fn export_then_import_gives_the_fixture_model() {
    let fx = Fixture::load();
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fixture.safetensors");
    let written = export(&fixture_model(&fx, &device), &RamDepthConfig::tiny(), &out).unwrap();
    assert_eq!(written, vec![out.clone(), out.with_extension("bpk")]);
    assert_eq!(recorded_config(&out).unwrap(), Some(RamDepthConfig::tiny()));

    // Our own formats record the config: no config needs naming.
    for path in &written {
        let (model, config) = load_model(path, None, &device).unwrap();
        assert_eq!(config, RamDepthConfig::tiny());
        assert_matches_fixture(&path.display().to_string(), &model, &fx, &device);
    }

    // What PyTorch would save after `load_state_dict` of the export: a bare
    // state dict and one nested under "state_dict".
    let (exported, _) = load_model(&out, None, &device).unwrap();
    let tensors = state_dict(&exported);
    for (name, key) in [("bare.pth", None), ("nested.pth", Some("state_dict"))] {
        let pth = dir.path().join(name);
        write_pth(&pth, &tensors, key);
        assert!(load_model(&pth, None, &device).unwrap_err().to_string().contains("records no model config"));
        let (model, _) = load_model(&pth, Some(&RamDepthConfig::tiny()), &device).unwrap();
        assert_matches_fixture(name, &model, &fx, &device);
    }
}

#[test]
fn weights_of_another_config_are_refused() {
    let fx = Fixture::load();
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny.safetensors");
    let model = fixture_model(&fx, &device);
    export(&model, &RamDepthConfig::tiny(), &out).unwrap();

    let ablation = RamDepthConfig { deformable: false, ..RamDepthConfig::tiny() };
    let e = load_model(&out, Some(&ablation), &device).unwrap_err().to_string();
    assert!(e.contains("tiny.safetensors") && e.contains("model.deformable is true in the checkpoint but false"), "{e}");

    // A .pth records nothing: the shapes speak, naming key and both shapes.
    let pth = dir.path().join("tiny.pth");
    write_pth(&pth, &state_dict(&model), None);
    let e = load_model(&pth, Some(&RamDepthConfig::paper()), &device).unwrap_err().to_string();
    assert!(e.contains("tiny.pth") && e.contains("has shape") && e.contains("expects"), "{e}");

    let missing = dir.path().join("nothing-here");
    let e = load_model(&missing, Some(&RamDepthConfig::tiny()), &device).unwrap_err().to_string();
    assert!(e.contains("nothing-here") && e.contains("no such"), "{e}");
    let odd = dir.path().join("weights.onnx");
    std::fs::write(&odd, b"x").unwrap();
    assert!(load_model(&odd, None, &device).unwrap_err().to_string().contains(".onnx"));
}

#[test]
fn trained_model_survives_export_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = training_config(dir.path(), &dir.path().join("data"), "export", 6, 6);
    let report = train_quietly(&cfg, StartOptions::default());
    let ckpt = report.run_dir.join("checkpoints").join(ramdepth_train::checkpoint::step_name(6));
    let device = Device::flex();
    let (trained, config) = load_model(&ckpt, None, &device).unwrap();

    let out = dir.path().join("export").join("trained.safetensors");
    export(&trained, &config, &out).unwrap();
    let val =
        ramdepth_train::data::validation_samples(&*ramdepth_train::data::open_dataset(&cfg.data, &cfg.data.val_split).unwrap(), &cfg.data, &device).unwrap();
    let predict = |m: &RamDepth| host(&m.valid().infer(&val[0].views, 4).depth());
    let expected = predict(&trained);
    // Training moved the BatchNorm statistics off their initial values, so
    // an export that dropped them would show here.
    assert_ne!(expected, predict(&config.init(&device)));
    for path in [out.clone(), out.with_extension("bpk")] {
        let (reloaded, _) = load_model(&path, Some(&config), &device).unwrap();
        assert_eq!(predict(&reloaded), expected, "{} changed the predictions", path.display());
    }
    assert!(Path::new(&out).is_file());
}
