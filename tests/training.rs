//! End-to-end training on generated data: the loss falls.

use ramdepth_tests::{logged_losses, train_quietly, training_config};
use ramdepth_train::trainer::StartOptions;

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
