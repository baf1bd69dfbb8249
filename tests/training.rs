//! End-to-end training on generated data: the loss falls.

use burn::tensor::Device;
use ramdepth_tests::{logged_losses, train_quietly, training_config};
use ramdepth_train::trainer::{validate, StartOptions};

#[test]
fn loss_falls_well_below_its_start() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = training_config(tmp.path(), &tmp.path().join("data"), "falls", 60, 60);
    let report = train_quietly(&cfg, StartOptions::default());
    assert_eq!(report.steps, 60);
    let l = logged_losses(&cfg.run_dir());
    assert_eq!(l.len(), 60, "one logged loss per step");
    let first: f64 = l[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(last < 0.6 * first, "loss went from {first:.4} to {last:.4}");
}

/// The report names the checkpoint `best` keeps: the lowest validation MAE
/// of the run, re-measured from the saved weights (equal to the logged
/// value), at a step where validation ran.
#[test]
fn the_report_names_the_best_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = training_config(tmp.path(), &tmp.path().join("data"), "best", 30, 30);
    cfg.train.val_every = 10;
    let report = train_quietly(&cfg, StartOptions::default());
    let logged: Vec<(usize, f64)> = std::fs::read_to_string(cfg.run_dir().join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            Some((v["step"].as_u64()? as usize, v.get("val")?.get("mae")?.as_f64()?))
        })
        .collect();
    assert_eq!(logged.iter().map(|l| l.0).collect::<Vec<_>>(), [0, 10, 20, 30], "validations logged");
    let (step, best) = report.best_validation.expect("a best checkpoint");
    let (log_step, log_mae) = logged[1..].iter().copied().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    assert_eq!(step, log_step);
    assert!((best.mae - log_mae).abs() <= 1e-6 * log_mae, "best re-measured {} vs logged {log_mae}", best.mae);
    assert!(best.mae <= report.final_validation.unwrap().mae);
    // The saved weights are those of that validation (what the report
    // re-measures when the best step is not the last).
    let model_config = cfg.model.resolve().unwrap();
    let (_, val) = ramdepth_train::data::prepare(&cfg.data, 1, cfg.seed, &Device::flex()).unwrap();
    let saved = ramdepth_train::checkpoint::load_checkpoint_model(&cfg.run_dir().join("best"), &model_config, &Device::flex()).unwrap();
    let again = validate(&saved, &val, cfg.data.val_iterations.expect("set in the test config")).unwrap();
    assert!((again.mae - log_mae).abs() <= 1e-6 * log_mae, "saved best validates to {} vs logged {log_mae}", again.mae);
}

/// The training loop reads from the device once a step: the loss and the
/// squared gradient norm together (the non-finite guard needs both before
/// the optimiser steps), where it read the norm tensor by tensor before
/// (193 reads a step with the loss); each logged step says how many it
/// made. The forward reads nothing: its geometry comes from the loader's
/// host copies of the cameras (`Views::cameras`).
#[test]
fn a_training_step_reads_the_device_once() {
    const READS_PER_STEP: u64 = 1;
    let tmp = tempfile::tempdir().unwrap();
    let cfg = training_config(tmp.path(), &tmp.path().join("data"), "reads", 4, 4);
    train_quietly(&cfg, StartOptions::default());
    let reads: Vec<u64> = std::fs::read_to_string(cfg.run_dir().join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("reads")?.as_u64())
        .collect();
    assert_eq!(reads.len(), 4, "each step logs its reads");
    assert!(reads.iter().all(|&r| r == READS_PER_STEP), "reads per step: {reads:?}, expected {READS_PER_STEP}");
}
