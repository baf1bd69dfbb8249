//! The run folder as a long run needs it: nothing written before a run is
//! accepted, one run at a time, names that stay inside `output_dir`, a
//! memory estimate checked before starting, and after a divergence a
//! checkpoint named only once its weights are known to be sound.

use burn::tensor::Device;
use ramdepth_tests::{train_quietly, training_config};
use ramdepth_train::checkpoint::load_checkpoint_model;
use ramdepth_train::trainer::{train, validate, RunFolder, StartOptions};
use ramdepth_train::TrainError;

#[test]
fn a_refused_start_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let config = training_config(tmp.path(), &tmp.path().join("data"), "run", 2, 1);
    train_quietly(&config, StartOptions::default());
    let config_toml = config.run_dir().join("config.toml");
    let before = std::fs::read(&config_toml).unwrap();
    let mut changed = config.clone();
    changed.optim.lr = 5e-3;
    let e = RunFolder::open(&changed, false).unwrap_err();
    assert!(matches!(e, TrainError::RunExists { .. }), "{e}");
    assert_eq!(std::fs::read(&config_toml).unwrap(), before, "a refused run rewrote config.toml");

    // Nor is a run folder made for a run too large for the memory allowed.
    let mut big = training_config(tmp.path(), &tmp.path().join("data"), "big", 2, 1);
    big.train.max_memory_gib = Some(0.001);
    let e = RunFolder::open(&big, false).unwrap_err();
    assert!(e.to_string().contains("GiB (estimate)"), "{e}");
    assert!(!big.run_dir().exists(), "a refused run made its folder");
}

#[test]
fn a_second_run_into_the_same_folder_is_refused_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let config = training_config(tmp.path(), &tmp.path().join("data"), "run", 2, 1);
    let held = RunFolder::open(&config, false).unwrap();
    let e = RunFolder::open(&config, false).unwrap_err();
    let message = e.to_string();
    assert!(matches!(e, TrainError::RunLocked { .. }) && message.contains(&std::process::id().to_string()), "{message}");
    drop(held);
    // Released with its holder.
    RunFolder::open(&config, false).unwrap();
}

#[test]
fn a_run_name_cannot_leave_output_dir() {
    let tmp = tempfile::tempdir().unwrap();
    for name in ["../x", "a/b", "..", ""] {
        let mut config = training_config(tmp.path(), &tmp.path().join("data"), "run", 2, 1);
        config.name = name.into();
        let e = RunFolder::open(&config, false).unwrap_err();
        assert!(matches!(e, TrainError::RunName(_)), "`{name}`: {e}");
    }
    assert!(!tmp.path().parent().unwrap().join("x").exists());
}

/// A learning rate of 1e38 turns the weights into ±1e38 after one step:
/// every later loss is non-finite. The run stops naming a checkpoint whose
/// weights validate to a finite error, not the newest step checkpoint.
#[test]
fn a_diverged_run_names_weights_that_still_work() {
    let tmp = tempfile::tempdir().unwrap();
    let mut config = training_config(tmp.path(), &tmp.path().join("data"), "diverge", 20, 1);
    config.optim.lr = 1e38;
    config.train.max_nonfinite = 3;
    let model_config = config.model.resolve().unwrap();
    let (mut source, val) = ramdepth_train::data::prepare(&config.data, 1, config.seed, &Device::flex()).unwrap();
    let e = train(&config, &model_config, &mut source, &val, &StartOptions { quiet: true, ..Default::default() }).unwrap_err();
    let TrainError::NonFinite { last_checkpoint: Some(named), .. } = e else { panic!("expected a stop after non-finite steps naming a checkpoint, got {e}") };
    let model = load_checkpoint_model(&named, &model_config, &Device::flex()).unwrap();
    let m = validate(&model, &val, 4).expect("validation samples");
    assert!(m.mae.is_finite(), "{} validates to MAE {}", named.display(), m.mae);
}

/// Model selection never touches the evaluation protocol's scenes: on a
/// real dataset (no `generate`) validating on them is refused unless asked
/// for, and `val_split = "holdout"` validates on scenes held out of the
/// training split instead.
#[test]
fn validation_is_held_out_of_training_and_off_the_evaluation_scenes() {
    use ramdepth_train::config::RunConfig;
    use ramdepth_train::data::{open_splits, scene_names};
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("bmvs");
    let synth = ramdepth_synth::SynthConfig { scenes: 10, views: 3, width: 32, height: 24, seed: 4, ..ramdepth_synth::SynthConfig::default() };
    ramdepth_synth::write_dataset(ramdepth_synth::Format::BlendedMvs, &synth, &root).unwrap();
    let config = |extra: &str| {
        let text = format!(
            "name = \"v\"\n[model]\npreset = \"tiny\"\n[data]\nkind = \"blendedmvs\"\nroot = \"{}\"\nheight = 24\nwidth = 32\nsources = 2\niterations = 2\n{extra}\n[train]\nsteps = 1\nval_every = 1\ncheckpoint_every = 1\n",
            root.display()
        );
        RunConfig::from_toml(&text, std::path::Path::new("v.toml")).unwrap().data
    };
    // BlendedMVS's protocol reports the validation list: validating on it is refused, naming the key.
    let e = open_splits(&config("val_split = \"val\"")).err().expect("a validation split on the evaluation scenes is refused").to_string();
    assert!(e.contains("data.val_split") && e.contains("evaluation protocol") && e.contains("holdout"), "{e}");
    open_splits(&config("val_split = \"val\"\nvalidate_on_eval_scenes = true")).expect("allowed when asked for");

    let (train, val) = open_splits(&config("val_split = \"holdout\"\nholdout_every = 4")).unwrap();
    let (train, val) = (scene_names(&*train), scene_names(&*val));
    let (all, _) = open_splits(&config("val_split = \"val\"\nvalidate_on_eval_scenes = true")).unwrap();
    let all = scene_names(&*all);
    assert_eq!((train.len(), val.len()), (6, 2), "8 training scenes, every 4th held out");
    assert!(val.iter().all(|s| all.contains(s) && !train.contains(s)), "held-out scenes come from the training split and leave it");

    let e = open_splits(&config("val_split = \"holdout\"\nholdout_every = 20")).err().expect("nothing to hold out").to_string();
    assert!(e.contains("holdout") && e.contains("8 scene"), "{e}");
}
