//! The `ramdepth` binary as a user and a scheduler run it. Killed with
//! SIGKILL at arbitrary moments and resumed each time, or stopped with
//! SIGTERM and continued with the command it prints, or failing a
//! checkpoint on a full disk, a training run ends with the parameters,
//! losses and validation figures of an uninterrupted one; a second signal
//! ends a run at once and leaves only whole checkpoints; `eval` and
//! `predict` stopped part way keep only whole outputs; and counts of zero
//! on the command line are refused, never a panic.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use burn::tensor::Device;
use ramdepth_train::checkpoint::{damage, load_checkpoint_model, step_checkpoints};
use ramdepth_train::config::RunConfig;

/// The exit status `ramdepth train` stops with on a signal (its default).
const STOPPED: i32 = 75;

fn ramdepth() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ramdepth"));
    // One thread: the same reduction order in every process (see tests/resume.rs).
    c.env("RAYON_NUM_THREADS", "1").stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

/// A 30-step run `name` with its runs in `dir` and its config at
/// `dir/<config_name>`, on the shared generated data.
fn write_config_as(dir: &Path, name: &str, config_name: &str) -> PathBuf {
    write_run_config(dir, &whole().data, name, config_name)
}

/// The 30-step run `name` on the data at `data`, written to `dir/<config_name>`.
fn write_run_config(dir: &Path, data: &Path, name: &str, config_name: &str) -> PathBuf {
    let mut config = ramdepth_tests::training_config(&dir.join("runs"), data, name, 30, 2);
    config.train.val_every = 5;
    let path = dir.join(config_name);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, config.to_toml()).unwrap();
    path
}

fn write_config(dir: &Path, name: &str) -> PathBuf {
    write_config_as(dir, name, &format!("{name}.toml"))
}

/// The uninterrupted run every interrupted one is compared with, trained
/// once for the tests of this binary; its folder also holds the generated
/// data they share.
struct Whole {
    dir: tempfile::TempDir,
    data: PathBuf,
    config: PathBuf,
}

fn whole() -> &'static Whole {
    static WHOLE: OnceLock<Whole> = OnceLock::new();
    WHOLE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let path = write_run_config(dir.path(), &data, "whole", "whole.toml");
        run_to_end(&path, false);
        Whole { dir, data, config: path }
    })
}

/// The parameters, losses and validations of `config`'s run equal the
/// uninterrupted run's (parameters within 1e-6: one thread, the same
/// reduction order in every process).
fn assert_same_as_whole(config: &Path, what: &str) {
    let (a, b) = (final_parameters(&whole().config), final_parameters(config));
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(a.len() == b.len() && diff <= 1e-6, "{what}: the parameters differ by {diff}");
    let run = RunConfig::from_file(config).unwrap().run_dir();
    let (whole_losses, whole_vals) = metrics(&whole().dir.path().join("runs/whole"));
    let (losses, vals) = metrics(&run);
    assert_eq!(whole_losses, losses, "{what}: the losses, step by step");
    assert_eq!(whole_vals, vals, "{what}: the validations");
}

/// `ramdepth train` of `config`, continuing it with `resume`.
fn train(config: &Path, resume: bool) -> Command {
    let mut c = ramdepth();
    c.args(["train", "--quiet", "--config"]).arg(config);
    if resume {
        c.arg("--resume");
    }
    c
}

fn run_to_end(config: &Path, resume: bool) {
    let out = train(config, resume).output().unwrap();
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
        let mut child = train(&killed, resume).spawn().unwrap();
        wait_for_step(&run, target, &mut child);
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
    assert_same_as_whole(&killed, &format!("after {kills} kills"));
}

/// Waits until `run`'s log reaches `step` (or the child ends, or two
/// minutes pass).
fn wait_for_step(run: &Path, step: usize, child: &mut Child) {
    let give_up = Instant::now() + Duration::from_secs(120);
    while logged_step(run) < step && child.try_wait().unwrap().is_none() && Instant::now() < give_up {
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn signal(child: &Child, signal: i32) {
    let pid = i32::try_from(child.id()).unwrap();
    // SAFETY: kill(2) on our own child's pid, which it still is: the child
    // has not been waited for.
    assert_eq!(unsafe { libc::kill(pid, signal) }, 0, "kill({pid}, {signal})");
}

/// What a stopped run printed: the step it stopped at and the command that
/// continues it (the line after "resume with … :").
fn stopped_at(out: &Output) -> (usize, String) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    let context = || format!("exit {:?}, stderr:\n{stderr}", out.status);
    assert_eq!(out.status.code(), Some(STOPPED), "{}", context());
    let line = stderr.lines().find(|l| l.starts_with("stopped at step ")).unwrap_or_else(|| panic!("no stop message: {}", context()));
    let step = line["stopped at step ".len()..].split(' ').next().unwrap().parse().unwrap();
    let mut lines = stderr.lines().skip_while(|l| !l.starts_with("resume with"));
    assert!(lines.next().is_some(), "no resume command: {}", context());
    (step, lines.next().unwrap_or_else(|| panic!("no resume command: {}", context())).trim().to_string())
}

/// `command` as a user pastes it into a shell, started in the background.
fn spawn_in_shell(command: &str) -> Child {
    let mut c = Command::new("sh");
    c.args(["-c", &format!("exec {command}")]).env("RAYON_NUM_THREADS", "1").stdout(Stdio::null()).stderr(Stdio::piped());
    c.spawn().unwrap()
}

#[test]
fn stopped_by_sigterm_it_checkpoints_the_step_and_its_printed_command_continues_it() {
    let tmp = tempfile::tempdir().unwrap();
    // A folder name with a space: the printed command must quote it.
    let config = write_config_as(tmp.path(), "stopped", "my configs/stopped.toml");
    let run = tmp.path().join("runs/stopped");
    let checkpoints = run.join("checkpoints");
    let mut command = format!("{} train --quiet --config '{}'", env!("CARGO_BIN_EXE_ramdepth"), config.display());
    let mut stops = Vec::new();
    // As with the kills: signals a few milliseconds after the log reaches
    // each target, landing in a step, a checkpoint write or a validation.
    let mut state = 0x9E37_79B9u32;
    for target in [3, 9, 15, 21, 26] {
        state = state.wrapping_mul(1_103_515_245).wrapping_add(12_345);
        let mut child = spawn_in_shell(&command);
        wait_for_step(&run, target, &mut child);
        std::thread::sleep(Duration::from_millis(u64::from((state >> 8) % 40)));
        if child.try_wait().unwrap().is_some() {
            let out = child.wait_with_output().unwrap();
            assert!(out.status.success(), "the run failed: {}", String::from_utf8_lossy(&out.stderr));
            break;
        }
        signal(&child, libc::SIGTERM);
        let out = child.wait_with_output().unwrap();
        let (step, next) = stopped_at(&out);
        assert!(step >= target, "stopped at step {step}, before the signal's target {target}");
        let ckpt = checkpoints.join(ramdepth_train::checkpoint::step_name(step));
        assert_eq!(damage(&ckpt), None, "the checkpoint of the step it stopped on, whole");
        assert!(next.ends_with("--resume"), "{next}");
        stops.push(step);
        command = next;
    }
    assert!(stops.len() >= 4, "only {} stops landed before the run finished: {stops:?}", stops.len());
    let out = spawn_in_shell(&command).wait_with_output().unwrap();
    assert!(out.status.success(), "the last resume failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_same_as_whole(&config, &format!("stopped at steps {stops:?}"));
}

#[test]
fn a_second_signal_ends_the_run_at_once_and_leaves_only_whole_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "twice");
    let run = tmp.path().join("runs/twice");
    let checkpoints = run.join("checkpoints");
    for (target, wait_ms) in [(5, 0), (12, 3)] {
        let resume = !step_checkpoints(&checkpoints).is_empty();
        let mut child = train(&config, resume).spawn().unwrap();
        wait_for_step(&run, target, &mut child);
        signal(&child, libc::SIGTERM);
        std::thread::sleep(Duration::from_millis(wait_ms));
        signal(&child, libc::SIGINT);
        let out = child.wait_with_output().unwrap();
        // As the second signal's default action would report it, 128 + its
        // number: both may be pending at once, and the lower is taken first.
        assert!(matches!(out.status.code(), Some(130 | 143)), "{:?}: {}", out.status, String::from_utf8_lossy(&out.stderr));
        for ckpt in step_checkpoints(&checkpoints) {
            assert_eq!(damage(&ckpt), None, "{} after a second signal", ckpt.display());
        }
    }
    run_to_end(&config, !step_checkpoints(&checkpoints).is_empty());
    assert_eq!(leftovers(&run), Vec::<String>::new(), "temporary files after the resume");
    assert_same_as_whole(&config, "after second signals");
}

/// Hidden temporaries (`.name.tmp`, `.name.old`) anywhere in `dir`.
fn leftovers(dir: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".tmp") || name.ends_with(".old") {
            found.push(entry.path().display().to_string());
        }
        if entry.path().is_dir() {
            found.extend(leftovers(&entry.path()));
        }
    }
    found
}

#[test]
fn a_full_disk_fails_the_checkpoint_cleanly_and_the_resume_is_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "full");
    let run = tmp.path().join("runs/full");
    let checkpoints = run.join("checkpoints");
    // A first checkpoint to keep: stop the run early.
    let mut child = train(&config, false).spawn().unwrap();
    wait_for_step(&run, 3, &mut child);
    signal(&child, libc::SIGTERM);
    let (step, _) = stopped_at(&child.wait_with_output().unwrap());
    let previous = checkpoints.join(ramdepth_train::checkpoint::step_name(step));
    // A file-size limit between the model's file and the optimizer's, which
    // is larger (two moments a parameter): the next checkpoint fails part
    // way, its model written and its optimizer state not.
    let size = |f: &str| std::fs::metadata(previous.join(f)).unwrap().len();
    let (model, optimizer) = (size("model.bpk"), size("optimizer.bpk"));
    let limit_kib = model / 1024 + 1;
    assert!(limit_kib * 1024 < optimizer, "model {model} B, optimizer {optimizer} B: no limit falls between");
    // Ignoring SIGXFSZ turns the limit into EFBIG, as ENOSPC would be.
    let script = format!("trap '' XFSZ; ulimit -f {limit_kib}; exec \"$0\" train --quiet --resume --config \"$1\"");
    let out = Command::new("bash")
        .args(["-c", &script, env!("CARGO_BIN_EXE_ramdepth")])
        .arg(&config)
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("optimizer.bpk") && stderr.contains("File too large"), "the error names the file and why: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(step_checkpoints(&checkpoints).pop(), Some(previous.clone()), "the previous checkpoint is still the newest");
    assert_eq!(damage(&previous), None, "and whole");
    assert_eq!(leftovers(&run), Vec::<String>::new(), "the failed checkpoint's files are removed");
    run_to_end(&config, true);
    assert_eq!(leftovers(&run), Vec::<String>::new(), "temporary files after the resume");
    assert_same_as_whole(&config, "after a full disk");
}

#[test]
fn eval_and_predict_stopped_part_way_keep_only_whole_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let checkpoint = step_checkpoints(&whole().dir.path().join("runs/whole/checkpoints")).pop().unwrap();

    // predict: a generated COLMAP scene, stopped after its first depth map
    // (at a size and iteration count that take a fifth of a second a view
    // here, so that the signal lands part way).
    let scene = tmp.path().join("scene");
    let synth = ramdepth()
        .args(["synth", "--format", "colmap", "--scenes", "1", "--views", "12", "--width", "160", "--height", "128", "--out"])
        .arg(&scene)
        .output()
        .unwrap();
    assert!(synth.status.success(), "{}", String::from_utf8_lossy(&synth.stderr));
    let colmap = find_file(&scene, "cameras.txt").parent().unwrap().to_path_buf();
    let out_dir = tmp.path().join("predicted");
    let mut child = ramdepth()
        .args([
            "predict",
            "--quiet",
            "--no-ply",
            "--sources",
            "2",
            "--candidates",
            "2",
            "--cycles",
            "8",
            "--size",
            "160x128",
            "--formats",
            "pfm,npy",
            "--checkpoint",
        ])
        .arg(&checkpoint)
        .arg("--colmap")
        .arg(&colmap)
        .arg("--out")
        .arg(&out_dir)
        .spawn()
        .unwrap();
    let depth_files = |ext: &str| -> Vec<PathBuf> {
        let listed = std::fs::read_dir(out_dir.join("depth")).into_iter().flatten().flatten().map(|e| e.path());
        listed.filter(|p| p.extension().is_some_and(|e| e == ext) && !p.file_name().unwrap().to_string_lossy().starts_with('.')).collect()
    };
    wait_until(&mut child, || !depth_files("pfm").is_empty());
    signal(&child, libc::SIGTERM);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.signal(), Some(libc::SIGTERM), "predict stops at once, by the signal: {}", String::from_utf8_lossy(&out.stderr));
    let (pfm, npy) = (depth_files("pfm"), depth_files("npy"));
    assert!(!pfm.is_empty() && pfm.len() < 12, "stopped part way: {} of 12 depth maps", pfm.len());
    for p in &pfm {
        let depth = ramdepth_data::formats::pfm::read_pfm(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert_eq!((depth.width, depth.height), (160, 128), "{}", p.display());
    }
    for p in &npy {
        ramdepth_data::formats::npy::read_npy(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }

    // eval: stopped after its first images (of 15, some 40 ms each), each
    // row in images.jsonl whole.
    let eval_config = tmp.path().join("eval.toml");
    let eval_text = format!(
        "name = \"stopped\"\ndevice = \"flex\"\noutput_dir = \"{}\"\n[data]\nkind = \"blendedmvs\"\nroot = \"{}\"\nsplit = \"all\"\nsources = 2\niterations = 48\nheight = 64\nwidth = 80\n",
        tmp.path().join("eval").display(),
        whole().data.display()
    );
    std::fs::write(&eval_config, eval_text).unwrap();
    let log = tmp.path().join("eval/stopped/images.jsonl");
    let mut child = ramdepth().args(["eval", "--quiet", "--config"]).arg(&eval_config).arg("--checkpoint").arg(&checkpoint).spawn().unwrap();
    wait_until(&mut child, || std::fs::read_to_string(&log).is_ok_and(|t| t.lines().count() >= 2));
    signal(&child, libc::SIGTERM);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.signal(), Some(libc::SIGTERM), "eval stops at once, by the signal: {}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.ends_with('\n'), "the last row is whole");
    for line in text.lines() {
        let row: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("a row that is not whole: {line}: {e}"));
        assert!(row["id"].is_string() && row.get("metrics").is_some(), "{line}");
    }
    assert!(!tmp.path().join("eval/stopped/metrics.json").exists(), "no summary of a stopped evaluation");
}

/// Polls `done` every millisecond until it holds; fails if the child ends
/// first or a minute passes.
fn wait_until(child: &mut Child, done: impl Fn() -> bool) {
    let give_up = Instant::now() + Duration::from_secs(60);
    while !done() {
        if let Some(status) = child.try_wait().unwrap() {
            let mut stderr = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
            panic!("ended ({status}) before it could be stopped part way:\n{stderr}");
        }
        assert!(Instant::now() < give_up, "timed out");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The first file called `name` under `dir`.
fn find_file(dir: &Path, name: &str) -> PathBuf {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.path().is_dir() {
                stack.push(e.path());
            } else if e.file_name() == name {
                return e.path();
            }
        }
    }
    panic!("no {name} under {}", dir.display())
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
