//! Devices and precisions as a user asks for them: data-parallel training
//! on two replicas of the CPU (`ramdepth train --devices`), and bad device
//! lists and precisions refused with the reason.

use std::process::{Command, Stdio};

fn ramdepth() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ramdepth"));
    c.env("RAYON_NUM_THREADS", "1").stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

/// A 4-step tiny run config `name` written into `dir`, and its path.
fn write_config(dir: &std::path::Path, name: &str) -> (ramdepth_train::config::RunConfig, std::path::PathBuf) {
    let config = ramdepth_tests::training_config(&dir.join("runs"), &dir.join("data"), name, 4, 2);
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, config.to_toml()).unwrap();
    (config, path)
}

#[test]
fn two_replicas_train_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let (config, path) = write_config(dir.path(), "two");
    let out = ramdepth().args(["train", "--quiet", "--devices", "2", "--config"]).arg(&path).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("on flex, flex"), "the log names both devices: {stderr}");
    // The run folder's config records the devices, so a resume trains as the run did.
    let saved = std::fs::read_to_string(config.run_dir().join("config.toml")).unwrap();
    assert!(saved.contains("devices = 2"), "{saved}");
    let resumed = ramdepth_train::config::RunConfig::from_file(&config.run_dir().join("config.toml")).unwrap();
    assert_eq!(resumed.effective_batch(), 2);
}

#[test]
fn bad_device_lists_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (config, path) = write_config(dir.path(), "bad");
    let mut cases = vec![("0", "at least one device"), ("flex,cuda:x", "unknown device `cuda:x`"), ("flex,", "device names separated by commas")];
    if !cfg!(feature = "cuda") {
        cases.push(("cuda:0,cuda:1", "rebuild with `--features cuda`"));
    }
    for (devices, expected) in cases {
        let out = ramdepth().args(["train", "--quiet", "--devices", devices, "--config"]).arg(&path).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(expected) && !stderr.contains("panicked"), "--devices {devices}: {stderr}");
    }
    assert!(!config.run_dir().join("checkpoints").exists(), "nothing was trained");
}

/// The replicas' graphs join at every BatchNorm; built concurrently,
/// burn-autodiff 0.22.1 can lose a node of one while merging it, and the
/// backward then panics ("graph tape has already been consumed"): seen once
/// in about 300 steps of `ramdepth train --devices 2` before the replicas
/// took turns (`SyncMember::take_turn`). A guard, not a reproduction: the
/// binary, whose main thread is one of rayon's two, trains many steps on
/// two replicas without losing one (without the turns such runs also
/// passed most of the time).
#[test]
fn many_steps_lose_no_graph_node() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = ramdepth_tests::training_config(&dir.path().join("runs"), &dir.path().join("data"), "many", 60, 60);
    config.train.devices = ramdepth_train::config::Devices::Count(2);
    let path = dir.path().join("many.toml");
    std::fs::write(&path, config.to_toml()).unwrap();
    let out = ramdepth().env("RAYON_NUM_THREADS", "2").args(["train", "--quiet", "--config"]).arg(&path).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !stderr.contains("panicked"), "{stderr}");
}

/// `--precision` on the commands that load weights: an unknown precision,
/// or one the device cannot compute in, is refused with the flag and the
/// reason, before any weights or data are read.
#[test]
fn predict_and_eval_refuse_a_precision_they_cannot_run() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/eval/sample_general.toml");
    let cases: [(&[&str], &str); 3] = [
        (&["predict", "--checkpoint", "missing.bpk", "--colmap", "missing", "--precision", "f64"], "unknown precision `f64`"),
        (&["predict", "--checkpoint", "missing.bpk", "--colmap", "missing", "--device", "ndarray", "--precision", "bf16"], "cannot compute in bf16"),
        (&["eval", "--checkpoint", "missing.bpk", "--config", config, "--precision", "f64"], "unknown precision `f64`"),
    ];
    for (args, expected) in cases {
        let out = ramdepth().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains("--precision") && stderr.contains(expected) && !stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}
