use std::path::PathBuf;

use anyhow::{Context, Result};
use ramdepth_train::config::RunConfig;
use ramdepth_train::error::TrainError;
use ramdepth_train::metrics::table;
use ramdepth_train::trainer::{train_in, RunFolder, StartOptions};
use tracing::info;

#[derive(clap::Args)]
pub struct Args {
    /// Run description (TOML), e.g. configs/sample.toml.
    #[arg(long)]
    config: PathBuf,
    /// Continue from the newest checkpoint of the run folder.
    #[arg(long, conflicts_with = "auto_resume")]
    resume: bool,
    /// Continue if the run folder has a checkpoint, else start afresh: one
    /// command line for a job that a scheduler may requeue.
    #[arg(long)]
    auto_resume: bool,
    /// Exit status of a run stopped by SIGTERM or SIGINT after writing its
    /// checkpoint (the status to tell a scheduler to requeue on).
    #[arg(long, default_value_t = crate::stop::STOPPED_EXIT_CODE, value_parser = clap::value_parser!(i32).range(1..=255))]
    stop_exit_code: i32,
    /// Start from other weights: a checkpoint folder, .safetensors, .bpk or
    /// PyTorch .pth of the run's model (e.g. the BlendedMVS checkpoint for
    /// DTU); unused with --resume.
    #[arg(long)]
    init: Option<PathBuf>,
    /// No progress bar (it draws only on a terminal in any case).
    #[arg(long)]
    quiet: bool,
    /// Refuse a run whose training step is estimated to need more than
    /// this many GiB (default: `train.max_memory_gib`, else the memory free).
    #[arg(long)]
    max_memory: Option<f64>,
    /// Train data-parallel on several devices (`train.devices`): a count,
    /// e.g. `2` (devices from the config's `device` on: cuda:0 and cuda:1),
    /// or a comma-separated list such as `cuda:0,cuda:2`, whose first
    /// becomes the run's `device`. Each device takes `train.batch_size`
    /// samples of every step.
    #[arg(long)]
    devices: Option<String>,
}

/// `--devices`: a count or a list of names.
fn parse_devices(value: &str) -> Result<ramdepth_train::config::Devices> {
    use ramdepth_train::config::Devices;
    if let Ok(n) = value.trim().parse::<usize>() {
        anyhow::ensure!(n > 0, "--devices 0: expected at least one device");
        return Ok(Devices::Count(n));
    }
    let names: Vec<String> = value.split(',').map(|n| n.trim().to_string()).collect();
    anyhow::ensure!(names.iter().all(|n| !n.is_empty()), "--devices {value}: expected a count or device names separated by commas");
    Ok(Devices::Names(names))
}

pub fn run(args: Args) -> Result<()> {
    let mut config = RunConfig::from_file(&args.config)?;
    if let Some(gib) = args.max_memory {
        anyhow::ensure!(gib.is_finite() && gib > 0.0, "--max-memory {gib}: expected a positive number of GiB");
        config.train.max_memory_gib = Some(gib);
    }
    if let Some(devices) = &args.devices {
        config.train.devices = parse_devices(devices)?;
        if let ramdepth_train::config::Devices::Names(names) = &config.train.devices {
            config.device = names[0].clone();
        }
        config.device_names().map_err(anyhow::Error::msg).with_context(|| format!("--devices {devices}"))?;
    }
    let model_config = config.model.resolve().with_context(|| format!("the [model] of {}", args.config.display()))?;
    // Before anything runs on the device: a precision is set only once.
    let inner = config.inner_device().with_context(|| format!("the device and precision of {}", args.config.display()))?;
    let resume = args.resume || (args.auto_resume && !ramdepth_train::checkpoint::step_checkpoints(&config.run_dir().join("checkpoints")).is_empty());
    // Accepted and locked before anything else is written.
    let folder = RunFolder::open(&config, resume).with_context(|| format!("training {}", config.run_dir().display()))?;
    crate::log::also_to(&folder.log_path()).with_context(|| format!("opening {}", folder.log_path().display()))?;
    if ramdepth_train::data::ensure_generated(&config.data).context("generating the synthetic dataset")? {
        info!("generated a synthetic {:?} dataset at {}", config.data.kind, config.data.root.display());
    }
    let (mut source, val) = ramdepth_train::data::prepare(&config.data, config.effective_batch(), config.seed, &inner).context("opening the training data")?;
    info!(
        "training {} ({} parameters) on {} ({}) for {} steps; {} validation samples; run folder {}",
        config.model.preset,
        model_config.init(&inner).parameter_count(),
        config.device_names().map(|d| d.join(", ")).unwrap_or_default(),
        config.precision,
        config.train.steps,
        val.len(),
        config.run_dir().display()
    );
    info!("operations: {}", ramdepth_model::ops::path_note(&inner));
    if let Some(note) = ramdepth_runtime::device::precision_note(&config.device, config.precision.as_str()) {
        tracing::warn!("{note}");
    }
    // With --init the starting point is those weights, not an untrained model.
    let start = if args.init.is_some() { "at --init" } else { "untrained" };
    let init = match (&args.init, resume) {
        (Some(path), false) => {
            let (model, _) = ramdepth_apps::interchange::load_model(path, Some(&model_config), &inner.clone().autodiff()).context("loading --init")?;
            Some(model)
        }
        _ => None,
    };
    // From here on a signal stops the run at a step boundary, with a
    // checkpoint; before, it ends the process as usual (nothing is lost).
    let (stop, received) = crate::stop::stop_on_signals()?;
    let options = StartOptions { resume, init, stop_after: None, quiet: args.quiet, stop };
    let report = match train_in(&folder, &config, &model_config, &mut source, &val, &options) {
        Ok(report) => report,
        Err(TrainError::Stopped { step, checkpoint }) => {
            let why = received.name().map_or("on request".to_string(), |s| format!("on {s}"));
            let cwd = std::env::current_dir().map_or(String::new(), |d| format!(" (from {})", d.display()));
            let message = match checkpoint {
                Some(c) => format!(
                    "stopped at step {step} {why}: checkpoint {}\nresume with{cwd}:\n  {}",
                    c.display(),
                    crate::stop::resume_command(std::env::args_os(), true)
                ),
                None => format!(
                    "stopped at step {step} {why}, before any step was trained: nothing to save\nstart again with{cwd}:\n  {}",
                    crate::stop::resume_command(std::env::args_os(), false)
                ),
            };
            return Err(crate::stop::Stopped { message, exit_code: args.stop_exit_code }.into());
        }
        Err(e) => return Err(anyhow::Error::new(e).context(format!("training {}", config.run_dir().display()))),
    };
    println!("\n{} steps in {:.0} s ({} skipped as non-finite)", report.steps, report.seconds, report.skipped_steps);
    println!("validation on scenes never trained on:\n");
    let mut rows = vec![(start.to_string(), report.initial_validation.clone()), ("trained".into(), report.final_validation.clone())];
    if report.final_foreign.is_some() {
        rows.push((format!("{start}, foreign sources"), report.initial_foreign.clone()));
        rows.push(("trained, foreign sources".into(), report.final_foreign.clone()));
    }
    if let Some((step, best)) = &report.best_validation {
        if *step != report.steps {
            rows.push((format!("best checkpoint (step {step}, `{}`)", report.run_dir.join("best").display()), Some(best.clone())));
        }
    }
    rows.push(("oracle constant (each image's true median)".into(), report.oracle_constant.clone()));
    print!("{}", table(&rows));
    println!("\nlog {0}/metrics.jsonl, curve {0}/loss.svg, checkpoints {0}/checkpoints", report.run_dir.display());
    Ok(())
}
