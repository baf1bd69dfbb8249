//! The `ramdepth` binary as a user runs it: killed with SIGKILL at
//! arbitrary moments and resumed each time, a training run ends with the
//! parameters, losses and validation figures of an uninterrupted one; and
//! counts of zero on the command line are refused, never a panic.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use ramdepth_train::checkpoint::{load_checkpoint_model, step_checkpoints};
use ramdepth_train::config::RunConfig;

fn ramdepth() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ramdepth"));
    // One thread: the same reduction order in every process (see tests/resume.rs).
    c.env("RAYON_NUM_THREADS", "1").stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn write_config(dir: &Path, name: &str) -> PathBuf {
    let mut config = ramdepth_tests::training_config(&dir.join("runs"), &dir.join("data"), name, 30, 2);
    config.train.val_every = 5;
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, config.to_toml()).unwrap();
    path
}

fn run_to_end(config: &Path, resume: bool) {
    let mut c = ramdepth();
    c.args(["train", "--quiet", "--config"]).arg(config);
    if resume {
        c.arg("--resume");
    }
    let out = c.output().unwrap();
    assert!(out.status.success(), "ramdepth train failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

fn metrics(run: &Path) -> (Vec<String>, Vec<String>) {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).expect("every metrics line is whole")).collect();
    let losses = lines.iter().filter(|v| v.get("loss").is_some()).map(|v| format!("{} {}", v["step"], v["loss"])).collect();
    let vals = lines.iter().filter(|v| v.get("val").is_some()).map(|v| format!("{} {}", v["step"], v["val"])).collect();
    (losses, vals)
}

fn final_parameters(config: &Path) -> Vec<f32> {
    let config = RunConfig::from_file(config).unwrap();
    let mc = config.model.resolve().unwrap();
    let last = step_checkpoints(&config.run_dir().join("checkpoints")).pop().expect("a final checkpoint");
    let model = load_checkpoint_model(&last, &mc, &Device::flex()).unwrap();
    ramdepth_tests::flat_parameters(&model).concat()
}

/// The highest step in a run's metrics log (0 before the first).
fn logged_step(run: &Path) -> usize {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["step"].as_u64()).max().unwrap_or(0) as usize
}

#[test]
fn killed_at_random_moments_and_resumed_it_ends_as_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = write_config(tmp.path(), "whole");
    run_to_end(&whole, false);

    let killed = write_config(tmp.path(), "killed");
    let run = tmp.path().join("runs/killed");
    let checkpoints = run.join("checkpoints");
    // Each try is killed a few milliseconds after its log reaches the next
    // of these steps: right after a step, inside a checkpoint write (every
    // even step), inside a validation (every fifth) or in the next forward,
    // as the delay falls. The delays come from a fixed sequence, so that a
    // failure reproduces; then one run is left to finish.
    let mut state = 0x2545_F491u32;
    let mut kills = 0;
    for target in [3, 6, 10, 14, 19, 23, 27] {
        state = state.wrapping_mul(1_103_515_245).wrapping_add(12_345);
        let delay = Duration::from_millis(u64::from((state >> 8) % 40));
        let resume = !step_checkpoints(&checkpoints).is_empty();
        let mut c = ramdepth();
        c.args(["train", "--quiet", "--config"]).arg(&killed);
        if resume {
            c.arg("--resume");
        }
        let mut child = c.spawn().unwrap();
        let give_up = Instant::now() + Duration::from_secs(120);
        while logged_step(&run) < target && child.try_wait().unwrap().is_none() && Instant::now() < give_up {
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(delay);
        if let Some(status) = child.try_wait().unwrap() {
            let mut stderr = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
            assert!(status.success(), "ramdepth train failed after {kills} kills:\n{stderr}");
            break;
        }
        child.kill().unwrap();
        child.wait().unwrap();
        kills += 1;
    }
    let resume = !step_checkpoints(&checkpoints).is_empty();
    run_to_end(&killed, resume);
    assert!(kills >= 5, "only {kills} kills landed before the run finished");

    let (a, b) = (final_parameters(&whole), final_parameters(&killed));
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(a.len() == b.len() && diff <= 1e-6, "after {kills} kills the parameters differ by {diff}");
    let (whole_losses, whole_vals) = metrics(&tmp.path().join("runs/whole"));
    let (killed_losses, killed_vals) = metrics(&run);
    assert_eq!(whole_losses, killed_losses, "after {kills} kills: the losses, step by step");
    assert_eq!(whole_vals, killed_vals, "after {kills} kills: the validations");
}

#[test]
fn zero_counts_on_the_command_line_are_errors_not_panics() {
    for args in [
        &["demo", "--iterations", "0"][..],
        &["demo", "--sources", "0"],
        &["bench", "--repeats", "0"],
        &["synth", "--format", "blendedmvs", "--scenes", "0", "--out", "x"],
    ] {
        let out = ramdepth().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains("at least 1") && !stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}
