//! A run killed after a checkpoint and resumed ends where an uninterrupted
//! one does: the same weights, BatchNorm statistics, averaged weights,
//! losses and validation figures, also when the checkpoint follows a
//! validation, when the newest checkpoint is damaged, when a crash left
//! `best/` half-replaced, and when another thread asked it to stop
//! ([`StopRequest`], what the `ramdepth` command's signal handlers set).
//!
//! Bitwise reproducibility needs a fixed reduction order: flex's
//! rayon-parallel reductions split work by stealing, so two runs on a busy
//! pool may round differently. The `one_thread` test binary, which these
//! tests share only with others that need the same, pins rayon to one
//! thread; resuming itself adds no difference at all.

use burn::tensor::Device;
use ramdepth_model::RamDepth;
use ramdepth_tests::{flat_parameters, logged_losses, one_rayon_thread, train_quietly, training_config};
use ramdepth_train::checkpoint::{load_checkpoint_average, load_checkpoint_model, step_checkpoints};
use ramdepth_train::config::RunConfig;
use ramdepth_train::error::TrainError;
use ramdepth_train::stop::StopRequest;
use ramdepth_train::trainer::{train, StartOptions, TrainReport};

/// The final step checkpoint's weights (running statistics included).
fn final_weights(config: &RunConfig) -> RamDepth {
    let mc = config.model.resolve().unwrap();
    let last = step_checkpoints(&config.run_dir().join("checkpoints")).pop().expect("a final checkpoint");
    load_checkpoint_model(&last, &mc, &Device::flex()).unwrap()
}

fn assert_same_weights(what: &str, a: &RamDepth, b: &RamDepth) {
    for ((name, x), (_, y)) in parameters(a).iter().zip(parameters(b).iter()) {
        let diff = x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(diff <= 1e-6, "{what}: {name} differs by {diff} between the uninterrupted and the resumed run");
    }
}

/// The validation lines of a run's metrics log, as written.
fn logged_validations(config: &RunConfig) -> Vec<String> {
    let text = std::fs::read_to_string(config.run_dir().join("metrics.jsonl")).unwrap();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("val").is_some())
        .map(|v| format!("{} {} {}", v["step"], v["val"], v["val_foreign"]))
        .collect()
}

/// Same weights, losses, validation lines and final validation.
fn assert_same_run(what: &str, whole: (&RunConfig, &TrainReport), resumed: (&RunConfig, &TrainReport)) {
    assert_same_weights(what, &final_weights(whole.0), &final_weights(resumed.0));
    assert_eq!(logged_losses(&whole.0.run_dir()), logged_losses(&resumed.0.run_dir()), "{what}: the same losses step by step");
    assert_eq!(logged_validations(whole.0), logged_validations(resumed.0), "{what}: the same validations");
    let mae = |r: &TrainReport| r.final_validation.as_ref().map(|m| (m.mae, m.rmse));
    assert_eq!(mae(whole.1), mae(resumed.1), "{what}: the same final validation");
    assert!(whole.1.final_validation.is_some(), "{what}: the run validates");
}

fn config(tmp: &std::path::Path, name: &str, val_every: usize, checkpoint_every: usize) -> RunConfig {
    let mut c = training_config(tmp, &tmp.join("data"), name, 12, checkpoint_every);
    c.train.val_every = val_every;
    c
}

#[test]
fn resumed_right_after_a_validation_or_between_two_validates_the_same() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    for (val_every, checkpoint_every, kill_at) in [(4, 4, 8), (4, 3, 6)] {
        let whole = config(tmp.path(), &format!("whole-{val_every}-{checkpoint_every}"), val_every, checkpoint_every);
        let whole_report = train_quietly(&whole, StartOptions::default());
        let split = config(tmp.path(), &format!("split-{val_every}-{checkpoint_every}"), val_every, checkpoint_every);
        train_quietly(&split, StartOptions { stop_after: Some(kill_at), ..Default::default() });
        let resumed = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
        let what = format!("validation every {val_every}, checkpoint every {checkpoint_every}, killed at {kill_at}");
        assert_same_run(&what, (&whole, &whole_report), (&split, &resumed));
    }
}

#[test]
fn a_damaged_newest_checkpoint_falls_back_to_the_newest_intact_one() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    let whole = config(tmp.path(), "whole", 4, 4);
    let whole_report = train_quietly(&whole, StartOptions::default());
    let split = config(tmp.path(), "split", 4, 4);
    train_quietly(&split, StartOptions { stop_after: Some(10), ..Default::default() });
    let ckpts = split.run_dir().join("checkpoints");
    // Killed while writing: step 10's model cut short after its rename (a
    // file system that reordered the writes), and a half-written folder of a
    // later checkpoint beside it.
    let model = ckpts.join("step-000000010/model.bpk");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::create_dir_all(ckpts.join(".step-000000012.tmp")).unwrap();
    std::fs::write(ckpts.join(".step-000000012.tmp/model.bpk"), b"partial").unwrap();
    let resumed = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
    assert_same_run("resumed from step 8 after step 10 was damaged", (&whole, &whole_report), (&split, &resumed));
    assert!(ckpts.join("corrupt/step-000000010/model.bpk").is_file(), "the damaged checkpoint is kept aside");

    // Every checkpoint damaged: a clear refusal, nothing resumed.
    for ckpt in step_checkpoints(&ckpts) {
        std::fs::write(ckpt.join("optimizer.bpk"), b"garbage").unwrap();
    }
    let model_config = split.model.resolve().unwrap();
    let (mut s, v) = ramdepth_train::data::prepare(&split.data, 1, split.seed, &Device::flex()).unwrap();
    let e = train(&split, &model_config, &mut s, &v, &StartOptions { resume: true, quiet: true, ..Default::default() }).unwrap_err();
    assert!(e.to_string().contains("no intact checkpoint"), "{e}");
}

#[test]
fn a_stop_requested_from_another_thread_checkpoints_its_step_and_resumes_the_same() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    let whole = config(tmp.path(), "whole", 4, 4);
    let whole_report = train_quietly(&whole, StartOptions::default());
    let split = config(tmp.path(), "split", 4, 4);
    let model_config = split.model.resolve().unwrap();
    let run = |options: StartOptions| {
        let (mut s, v) = ramdepth_train::data::prepare(&split.data, 1, split.seed, &Device::flex()).unwrap();
        train(&split, &model_config, &mut s, &v, &StartOptions { quiet: true, ..options })
    };
    // Asked before the first step: nothing trained, nothing saved.
    let stop = StopRequest::new();
    stop.request();
    match run(StartOptions { stop, ..Default::default() }) {
        Err(TrainError::Stopped { step: 0, checkpoint: None }) => {}
        other => panic!("expected a stop at step 0 without a checkpoint, got {:?}", other.map(|r| r.steps)),
    }
    assert!(step_checkpoints(&split.run_dir().join("checkpoints")).is_empty());
    // Asked once the log shows step 5, between the checkpoints of steps 4 and 8.
    let stop = StopRequest::new();
    let asker = {
        let (stop, log) = (stop.clone(), split.run_dir().join("metrics.jsonl"));
        std::thread::spawn(move || {
            let losses = || std::fs::read_to_string(&log).unwrap_or_default().lines().filter(|l| l.contains("\"loss\"")).count();
            while losses() < 5 {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            stop.request();
        })
    };
    let (step, checkpoint) = match run(StartOptions { stop, ..Default::default() }) {
        Err(TrainError::Stopped { step, checkpoint: Some(c) }) => (step, c),
        other => panic!("expected a stop with a checkpoint, got {:?}", other.map(|r| r.steps)),
    };
    asker.join().unwrap();
    assert!(step >= 5, "stopped at step {step}, before it was asked");
    assert_eq!(checkpoint, split.run_dir().join("checkpoints").join(ramdepth_train::checkpoint::step_name(step)), "the checkpoint of the step it stopped on");
    let resumed = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
    assert_same_run(&format!("stopped on request at step {step}"), (&whole, &whole_report), (&split, &resumed));
}

#[test]
fn a_best_folder_lost_between_two_renames_is_restored() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    let split = config(tmp.path(), "split", 4, 4);
    train_quietly(&split, StartOptions { stop_after: Some(8), ..Default::default() });
    let run = split.run_dir();
    // The crash came after `best` was moved aside and before the new copy
    // was renamed into place.
    std::fs::rename(run.join("best"), run.join(".best.old")).unwrap();
    let resumed = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
    assert!(run.join("best/model.bpk").is_file(), "best/ restored");
    let (step, best) = resumed.best_validation.expect("the report names the best checkpoint");
    assert!(best.mae.is_finite() && step > 0 && step <= 12);
}

fn parameters(model: &RamDepth) -> Vec<(String, Vec<f32>)> {
    ramdepth_model::weights::state_shapes(model).keys().cloned().zip(flat_parameters(model)).collect()
}

#[test]
fn killed_and_resumed_run_matches_an_uninterrupted_one() {
    let _serial = one_rayon_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // With a moving average of the weights, which must survive the kill too.
    let mut whole = training_config(tmp.path(), &data, "whole", 12, 4);
    whole.train.ema_decay = Some(0.8);
    train_quietly(&whole, StartOptions::default());
    let mut split = training_config(tmp.path(), &data, "split", 12, 4);
    split.train.ema_decay = Some(0.8);
    // Killed right after the checkpoint of step 8 ...
    let first = train_quietly(&split, StartOptions { stop_after: Some(8), ..Default::default() });
    assert_eq!(first.steps, 8);
    // ... then resumed.
    let second = train_quietly(&split, StartOptions { resume: true, ..Default::default() });
    assert_eq!(second.steps, 12);

    let device = Device::flex();
    let mc = whole.model.resolve().unwrap();
    let last = |c: &ramdepth_train::config::RunConfig| step_checkpoints(&c.run_dir().join("checkpoints")).pop().unwrap();
    let a = load_checkpoint_model(&last(&whole), &mc, &device).unwrap();
    let b = load_checkpoint_model(&last(&split), &mc, &device).unwrap();
    let a_avg = load_checkpoint_average(&last(&whole), &mc, &device).unwrap().expect("the average is checkpointed");
    let b_avg = load_checkpoint_average(&last(&split), &mc, &device).unwrap().expect("the average is checkpointed");
    for (what, a, b) in [("weights", &a, &b), ("averaged weights", &a_avg, &b_avg)] {
        for ((name, x), (_, y)) in parameters(a).iter().zip(parameters(b).iter()) {
            let diff = x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
            assert!(diff <= 1e-6, "{what}: {name} differs by {diff} between the uninterrupted and the resumed run");
        }
    }
    // The average lags the weights (decay 0.8 over 12 steps).
    let lag = parameters(&a)
        .iter()
        .zip(parameters(&a_avg).iter())
        .map(|((_, x), (_, y))| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max))
        .fold(0.0f32, f32::max);
    assert!(lag > 1e-4, "the averaged weights equal the weights");
    assert_eq!(logged_losses(&whole.run_dir()), logged_losses(&split.run_dir()), "the same losses step by step");
    // Resuming a finished run does nothing more; starting over an existing run is refused.
    let again = std::panic::catch_unwind(|| {
        let model_config = split.model.resolve().unwrap();
        let (mut s, v) = ramdepth_train::data::prepare(&split.data, 1, split.seed, &Device::flex()).unwrap();
        train(&split, &model_config, &mut s, &v, &StartOptions { quiet: true, ..Default::default() }).map(|_| ())
    });
    assert!(matches!(again, Ok(Err(_))), "a second fresh start over existing checkpoints must be refused");
}
