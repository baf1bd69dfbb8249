//! The training loop: a custom loop rather than burn-train's `Learner`,
//! because every step needs the global-norm clipping with the pre-clip norm
//! logged, non-finite steps skipped and counted, and a resume that restores
//! the data order from the step alone; the loop stays readable in one screen.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use ramdepth_model::{RamDepth, RamDepthConfig, Views};
use serde::Serialize;
use tracing::{info, warn};

use crate::checkpoint::{self, TrainState};
use crate::clip::{self, clip_to};
use crate::config::RunConfig;
use crate::ema::WeightAverage;
use crate::error::TrainError;
use crate::metrics::{image_metrics, oracle_constant_metrics, DepthMetrics, MetricsMean};
use crate::plot::plot_curves;
use crate::progress;
use crate::reads;
use crate::replicas::{step_gradients, StepGradients};
use crate::stop::StopRequest;

/// A training batch as the model consumes it. With pose normalisation the
/// poses and `gt` are already divided by each item's scale.
pub struct Batch {
    pub views: Views,
    /// `[B, 1, H, W]`, 0 (or non-finite) where invalid.
    pub gt: Tensor<4>,
}

/// One validation sample: views (normalised or not), the ground truth in
/// scene units and the scale that turns the prediction back into them.
pub struct ValSample {
    pub views: Views,
    /// The same sample with another scene's source images (cameras kept),
    /// when the config asks for that control.
    pub foreign: Option<Views>,
    pub gt: Vec<f32>,
    pub scale: f32,
    pub scene: String,
}

/// Where training batches come from: deterministic in (seed, step), so a
/// resumed run sees the same batches as an uninterrupted one.
pub trait BatchSource {
    fn batch(&mut self, step: usize, device: &Device) -> Result<Batch, TrainError>;
    /// The batch of `step` as one equal share per device, each on its own
    /// device, in order. By default the batch is made on the first device
    /// and its shares copied on from there; a source with host buffers
    /// (the loader's) sends each share straight to its device.
    fn shares(&mut self, step: usize, devices: &[Device]) -> Result<Vec<Batch>, TrainError> {
        let batch = self.batch(step, &devices[0])?;
        crate::replicas::split(batch, devices)
    }
    /// Samples per epoch, for the progress display.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How to start.
#[derive(Clone, Debug, Default)]
pub struct StartOptions {
    /// Continue from the newest checkpoint of the run folder.
    pub resume: bool,
    /// Start a fresh run from these weights instead of an untrained model:
    /// a model of the run's config on its training device
    /// (`config.inner_device()?.autodiff()`), loaded by the caller from
    /// whatever format it reads. Unused when resuming.
    pub init: Option<RamDepth>,
    /// Stop after this step as if killed (tests of resuming).
    pub stop_after: Option<usize>,
    /// Hide the progress bar (it draws only on a terminal in any case).
    pub quiet: bool,
    /// Read between steps: once set, the run writes a checkpoint at the
    /// step it reached and returns [`TrainError::Stopped`].
    pub stop: StopRequest,
}

/// A run folder taken by one run: accepted (a fresh start over no
/// checkpoints, or a resume of a folder that has some), locked against a
/// second run, its `config.toml` written. Nothing is written into the
/// folder before it is accepted; the lock lasts as long as this value.
#[derive(Debug)]
pub struct RunFolder {
    pub run_dir: PathBuf,
    pub checkpoints: PathBuf,
    resume: bool,
    _lock: File,
}

/// The lock file of a run folder; it holds the process id of its holder.
pub const LOCK_FILE: &str = ".lock";
/// The human-readable log the `ramdepth` command writes in a run folder.
pub const LOG_FILE: &str = "train.log";

impl RunFolder {
    /// Accepts and locks `config`'s run folder for a fresh start
    /// (`resume = false`: refused where checkpoints exist) or a resume
    /// (refused where there is no run folder).
    pub fn open(config: &RunConfig, resume: bool) -> Result<Self, TrainError> {
        crate::config::check_run_name(&config.name).map_err(TrainError::RunName)?;
        check_memory(config)?;
        let run_dir = config.run_dir();
        let checkpoints = run_dir.join("checkpoints");
        let refuse_fresh = || match checkpoint::step_checkpoints(&checkpoints).pop() {
            Some(ckpt) if !resume => Err(TrainError::RunExists { run_dir: run_dir.clone(), checkpoint: ckpt }),
            _ => Ok(()),
        };
        refuse_fresh()?;
        if resume && !checkpoints.is_dir() {
            return Err(TrainError::NothingToResume { dir: checkpoints });
        }
        // Accepted as far as the folder tells: from here on it may be written.
        std::fs::create_dir_all(&run_dir).map_err(TrainError::io("creating", &run_dir))?;
        let lock_path = run_dir.join(LOCK_FILE);
        let mut lock =
            OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&lock_path).map_err(TrainError::io("opening", &lock_path))?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = lock.read_to_string(&mut holder);
                return Err(TrainError::RunLocked { run_dir, holder: holder.trim().to_string() });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(TrainError::io("locking", &lock_path)(e)),
        }
        lock.set_len(0).and_then(|_| lock.rewind()).and_then(|_| write!(lock, "{}", std::process::id())).map_err(TrainError::io("writing", &lock_path))?;
        // Another run may have written checkpoints between the check and the lock.
        refuse_fresh()?;
        std::fs::create_dir_all(&checkpoints).map_err(TrainError::io("creating", &checkpoints))?;
        let config_path = run_dir.join("config.toml");
        let tmp = run_dir.join(".config.toml.tmp");
        std::fs::write(&tmp, config.to_toml()).map_err(TrainError::io("writing", &tmp))?;
        std::fs::rename(&tmp, &config_path).map_err(TrainError::io("renaming into place", &config_path))?;
        Ok(Self { run_dir, checkpoints, resume, _lock: lock })
    }

    /// Where the `ramdepth` command writes its log of this run.
    pub fn log_path(&self) -> PathBuf {
        self.run_dir.join(LOG_FILE)
    }
}

/// Refuses a run whose training step is estimated to need more memory
/// than `train.max_memory_gib` or, without it and on a CPU device, than the
/// machine has free.
pub fn check_memory(config: &RunConfig) -> Result<(), TrainError> {
    use ramdepth_runtime::memory::{check, estimate_bytes, gib_to_bytes, Work};
    let model_config = config.model.resolve().map_err(TrainError::Invalid)?;
    let d = &config.data;
    let need = estimate_bytes(&model_config, d.height, d.width, d.sources, d.iterations, config.train.batch_size, Work::Training);
    // With several devices each holds one replica and its share.
    let per_device = if config.effective_batch() > config.train.batch_size { " per device" } else { "" };
    let what = format!(
        "a training step at {}×{} with batch {}{per_device}, {} sources and {} iterations",
        d.width, d.height, config.train.batch_size, d.sources, d.iterations
    );
    match config.train.max_memory_gib.and_then(gib_to_bytes) {
        Some(limit) => Ok(check(what, need, Some(limit))?),
        // The host's free memory bounds a CPU run only; a GPU run's own
        // memory is not what /proc/meminfo reports.
        None if ramdepth_runtime::device::is_cpu_device_name(&config.device) => Ok(check(what, need, None)?),
        None => Ok(()),
    }
}

/// Keeps the lines of a metrics log up to `step` (none for a fresh start),
/// so that a resumed run logs each step once; a line a kill cut short is
/// dropped with the rest.
fn trim_metrics(path: &Path, step: Option<usize>) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: String = match step {
        None => String::new(),
        Some(step) => text
            .lines()
            .take_while(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s as usize <= step))
            .map(|l| format!("{l}\n"))
            .collect(),
    };
    if kept.len() != text.len() {
        let tmp = path.with_extension("jsonl.tmp");
        std::fs::write(&tmp, kept).map_err(TrainError::io("writing", &tmp))?;
        std::fs::rename(&tmp, path).map_err(TrainError::io("renaming into place", path))?;
    }
    Ok(())
}

/// Whether every weight and running statistic is finite (a sum per tensor:
/// any NaN or infinity, or values so large their sum overflows, fail it).
pub fn weights_finite(model: &RamDepth) -> bool {
    use burn::module::{ModuleVisitor, Param};
    struct Check(bool);
    impl ModuleVisitor for Check {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.0 {
                self.0 = param.val().sum().into_scalar::<f32>().is_finite();
            }
        }
    }
    let mut check = Check(true);
    model.visit(&mut check);
    check.0
}

#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub steps: usize,
    pub seconds: f64,
    pub skipped_steps: usize,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    /// Validation before training and at the end.
    pub initial_validation: Option<DepthMetrics>,
    pub final_validation: Option<DepthMetrics>,
    /// The same with foreign sources (`data.val_foreign`).
    pub initial_foreign: Option<DepthMetrics>,
    pub final_foreign: Option<DepthMetrics>,
    /// The checkpoint `best` keeps (lowest validation MAE): its step and
    /// its validation, re-measured from the saved weights.
    pub best_validation: Option<(usize, DepthMetrics)>,
    /// Each validation image predicted as its own true median depth.
    pub oracle_constant: Option<DepthMetrics>,
    pub run_dir: PathBuf,
}

#[derive(Serialize)]
struct LogLine {
    step: usize,
    loss: Option<f64>,
    lr: f64,
    grad_norm: f64,
    seconds: f64,
    skipped: bool,
    /// Reads from the device back to the host during the step
    /// ([`crate::reads`]).
    reads: usize,
}

/// The loss and the global gradient norm of a step in one read.
fn loss_and_norm(model: &RamDepth, grads: &burn::optim::GradientsParams, loss: Tensor<1>) -> (f64, f64) {
    let device = loss.device();
    let loss = loss.cast(burn::tensor::FloatDType::F32).reshape([1]);
    let both = match clip::squared_norm(model, grads) {
        Some(squared) => Tensor::cat(vec![loss, squared.to_device(&device)], 0),
        None => Tensor::cat(vec![loss.clone(), loss.zeros_like()], 0),
    };
    let values = reads::values(both);
    (values[0] as f64, (values[1] as f64).sqrt())
}

/// Validation MAE and friends: inference (BatchNorm on running statistics)
/// on every sample, metrics per image in scene units, then the mean.
pub fn validate(model: &RamDepth, samples: &[ValSample], iterations: usize) -> Option<DepthMetrics> {
    validate_views(model, samples, iterations, |s| Some(&s.views))
}

/// As [`validate`], with each sample's foreign sources (`None` without them).
pub fn validate_foreign(model: &RamDepth, samples: &[ValSample], iterations: usize) -> Option<DepthMetrics> {
    validate_views(model, samples, iterations, |s| s.foreign.as_ref())
}

fn validate_views(model: &RamDepth, samples: &[ValSample], iterations: usize, views: impl Fn(&ValSample) -> Option<&Views>) -> Option<DepthMetrics> {
    let model = model.valid();
    let mut mean = MetricsMean::default();
    for s in samples {
        let Some(v) = views(s) else { continue };
        let depth = model.infer(v, iterations).depth();
        let pred: Vec<f32> = depth.try_to_vec_as::<f32>().expect("f32 depth").iter().map(|d| d * s.scale).collect();
        if let Some(m) = image_metrics(&pred, &s.gt) {
            mean.add(&m);
        }
    }
    mean.mean()
}

fn optimizer(config: &RunConfig) -> ModuleOptimizer {
    let o = &config.optim;
    AdamWConfig::new().with_beta_1(o.beta1 as f32).with_beta_2(o.beta2 as f32).with_epsilon(o.eps as f32).with_weight_decay(o.weight_decay as f32).init()
}

/// Trains as `config` says: takes the run folder ([`RunFolder::open`]),
/// then [`train_in`] it.
pub fn train(
    config: &RunConfig,
    model_config: &RamDepthConfig,
    source: &mut dyn BatchSource,
    val: &[ValSample],
    options: &StartOptions,
) -> Result<TrainReport, TrainError> {
    let folder = RunFolder::open(config, options.resume)?;
    train_in(&folder, config, model_config, source, val, options)
}

/// What a resume starts from.
struct Resumed {
    model: RamDepth,
    average: Option<RamDepth>,
    optim: ModuleOptimizer,
    state: TrainState,
}

fn load_resume(ckpt: &Path, model_config: &RamDepthConfig, config: &RunConfig, device: &Device) -> Result<Resumed, TrainError> {
    checkpoint::check_config(ckpt, model_config)?;
    let model = checkpoint::load_checkpoint_model(ckpt, model_config, device)?;
    let average = checkpoint::load_checkpoint_average(ckpt, model_config, device)?;
    let (optim, state) = checkpoint::load_checkpoint_state(ckpt, optimizer(config))?;
    Ok(Resumed { model, average, optim, state })
}

/// The newest intact step checkpoint, loaded. A damaged one (by its
/// manifest, or failing to load) is moved into `checkpoints/corrupt/` with
/// a warning and the next older one tried; a checkpoint of another model
/// config is an error, not damage.
fn resume_from_newest_intact(dir: &Path, model_config: &RamDepthConfig, config: &RunConfig, device: &Device) -> Result<Resumed, TrainError> {
    let mut candidates = checkpoint::step_checkpoints(dir);
    let mut set_aside = Vec::new();
    while let Some(ckpt) = candidates.pop() {
        let loaded: Result<Resumed, String> = match checkpoint::damage(&ckpt) {
            Some(why) => Err(why),
            None => match load_resume(&ckpt, model_config, config, device) {
                Ok(r) => Ok(r),
                Err(e @ TrainError::ConfigMismatch { .. }) => return Err(e),
                Err(e) => Err(crate::error::one_line(&e)),
            },
        };
        match loaded {
            Ok(r) => {
                if !set_aside.is_empty() {
                    warn!("resuming from {} (step {}), the newest intact checkpoint", ckpt.display(), r.state.step);
                }
                return Ok(r);
            }
            Err(why) => {
                let aside = checkpoint::quarantine(&ckpt)?;
                warn!("checkpoint {} is damaged ({why}): moved to {}", ckpt.display(), aside.display());
                set_aside.push(aside);
            }
        }
    }
    Err(TrainError::NoIntactCheckpoint { dir: dir.to_path_buf(), set_aside })
}
/// Trains in a run folder taken by [`RunFolder::open`]. Messages (each
/// validation, skipped steps, checkpoints, resume decisions) are `tracing`
/// events: install a subscriber to see or keep them (the `ramdepth`
/// command writes them to standard error and to the run's `train.log`).
pub fn train_in(
    folder: &RunFolder,
    config: &RunConfig,
    model_config: &RamDepthConfig,
    source: &mut dyn BatchSource,
    val: &[ValSample],
    options: &StartOptions,
) -> Result<TrainReport, TrainError> {
    if config.device == "ndarray" && !model_config.convex_upsampling {
        return Err(TrainError::NoBilinearBackward);
    }
    // The model and the optimiser live on the first device; with several,
    // each runs a replica on its share of every batch.
    let devices: Vec<Device> = config.inner_devices()?.into_iter().map(|d| d.autodiff()).collect();
    let device = devices[0].clone();
    let (run_dir, ckpt_dir) = (folder.run_dir.clone(), folder.checkpoints.clone());
    let run_toml = config.to_toml();

    device.seed(config.seed);
    let mut model = model_config.init(&device);
    let mut optim = optimizer(config);
    let mut state = TrainState { step: 0, seed: config.seed, best_mae: None, skipped_steps: 0 };
    let mut resumed_average = None;
    if folder.resume {
        if let Some(what) = checkpoint::recover_interrupted(&run_dir, "best")? {
            warn!("{what}");
        }
        for what in checkpoint::sweep_interrupted(&ckpt_dir)? {
            warn!("{what}");
        }
        let r = resume_from_newest_intact(&ckpt_dir, model_config, config, &device)?;
        (model, resumed_average, optim, state) = (r.model, r.average, r.optim, r.state);
        if state.best_mae.is_some() && !run_dir.join("best").join("state.json").is_file() {
            warn!("{} is missing and cannot be restored: the next validation starts a new best", run_dir.join("best").display());
            state.best_mae = None;
        }
        info!("resuming {} at step {}", run_dir.display(), state.step);
    } else if let Some(init) = &options.init {
        model = init.clone();
    }
    // A run resumed from a checkpoint without an average starts one there.
    let mut average = config.train.ema_decay.map(|d| WeightAverage::new(resumed_average.as_ref().unwrap_or(&model), d));
    // What validation sees and `best` keeps: the average when there is one.
    let validated = |model: &RamDepth, average: &Option<WeightAverage>| match average {
        Some(a) => a.averaged(model),
        None => model.valid(),
    };

    let log_path = run_dir.join("metrics.jsonl");
    trim_metrics(&log_path, folder.resume.then_some(state.step))?;
    let mut log = OpenOptions::new().create(true).append(true).open(&log_path).map_err(TrainError::io("opening", &log_path))?;
    let val_iterations = config.data.val_iterations.unwrap_or(10 * config.data.sources);
    let initial_validation = if state.step == 0 { validate(&model, val, val_iterations) } else { None };
    let initial_foreign = if state.step == 0 { validate_foreign(&model, val, val_iterations) } else { None };
    if let Some(m) = &initial_validation {
        writeln!(log, "{}", serde_json::json!({"step": 0, "val": m, "val_foreign": initial_foreign})).map_err(TrainError::io("writing", &log_path))?;
        info!("step 0: validation MAE {:.4} RMSE {:.4} rel. {:.4}{}", m.mae, m.rmse, m.rel_mae, foreign_note(&initial_foreign));
    }

    let total = config.train.steps;
    let end = options.stop_after.map_or(total, |s| s.min(total));
    let bar = if options.quiet { ProgressBar::hidden() } else { ProgressBar::new(total as u64) };
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]").expect("template"));
    bar.set_position(state.step as u64);
    let _shown = progress::show(&bar);
    let (mut first_loss, mut last_loss, mut nonfinite_run) = (None, None, 0usize);
    // The weights of the last step whose loss was finite (before its update,
    // which may be the one that diverged).
    let mut last_finite: Option<RamDepth> = None;
    let start = Instant::now();
    let deadline = config.train.max_minutes.map(|m| m * 60.0);
    let gamma = config.optim.gamma as f32;
    let batch_items = config.effective_batch() as f64;
    let first_step = state.step;
    bar.reset_eta();

    while state.step < end {
        if options.stop.is_requested() {
            bar.finish_and_clear();
            return Err(stop_here(&ckpt_dir, state.step, first_step, || {
                write_step_checkpoint(&ckpt_dir, &model, &average, model_config, &optim, &state, &run_toml, config)
            })?);
        }
        let step = state.step;
        let lr = config.schedule.lr(config.optim.lr, step, total);
        let shares = source.shares(step, &devices)?;
        // BatchNorm folds each forward's batch statistics into its running
        // ones: a skipped step must take them back.
        let statistics: Vec<_> = model.batch_norms().iter().map(|bn| bn.statistics()).collect();
        let reads_before = reads::count();
        let StepGradients { loss, mut grads } = step_gradients(&model, shares, &devices, config.data.iterations, gamma)?;
        // The step's one read: the loss and the squared gradient norm.
        let (loss_value, norm) = loss_and_norm(&model, &grads, loss);
        clip_to(&model, &mut grads, norm, config.optim.clip_norm);
        let finite = loss_value.is_finite() && norm.is_finite();
        if finite {
            // A copy of its own (`valid` copies the running statistics, which
            // a clone would share with the model).
            last_finite = Some(model.valid());
            model = optim.step(lr, model, grads);
            if let Some(a) = &mut average {
                a.update(&model);
            }
            nonfinite_run = 0;
            first_loss.get_or_insert(loss_value);
            last_loss = Some(loss_value);
        } else {
            for (bn, stats) in model.batch_norms().into_iter().zip(statistics) {
                bn.restore_statistics(stats);
            }
            state.skipped_steps += 1;
            nonfinite_run += 1;
            warn!("step {step}: non-finite loss {loss_value} or gradient norm {norm}; step skipped");
            if nonfinite_run >= config.train.max_nonfinite {
                let good = last_finite.as_ref().unwrap_or(&model);
                let last_checkpoint = keep_last_finite(&run_dir, good, &device, model_config, &optim, &state, &run_toml, val, val_iterations)?;
                return Err(TrainError::NonFinite { count: nonfinite_run, last_checkpoint });
            }
        }
        let step_reads = reads::count() - reads_before;
        state.step += 1;
        let elapsed = start.elapsed().as_secs_f64();
        if state.step.is_multiple_of(config.train.log_every) || !finite {
            let line =
                LogLine { step: state.step, loss: finite.then_some(loss_value), lr, grad_norm: norm, seconds: elapsed, skipped: !finite, reads: step_reads };
            writeln!(log, "{}", serde_json::to_string(&line).expect("log line")).map_err(TrainError::io("writing", &log_path))?;
        }
        let speed = (state.step - first_step) as f64 * batch_items / elapsed.max(1e-9);
        bar.set_position(state.step as u64);
        bar.set_message(format!("loss {loss_value:.4} lr {lr:.1e} |g| {norm:.3} {speed:.1} samples/s"));

        let out_of_time = deadline.is_some_and(|d| elapsed >= d);
        let last_step = state.step == total || out_of_time;
        // `stop_after` stands for a kill right after that step's checkpoint.
        let stopping = state.step == end && !last_step;
        if state.step.is_multiple_of(config.train.val_every) || last_step {
            let checked = validated(&model, &average);
            if let Some(m) = validate(&checked, val, val_iterations) {
                let foreign = validate_foreign(&checked, val, val_iterations);
                writeln!(log, "{}", serde_json::json!({"step": state.step, "seconds": elapsed, "val": m, "val_foreign": foreign}))
                    .map_err(TrainError::io("writing", &log_path))?;
                info!("step {}: validation MAE {:.4} RMSE {:.4} rel. {:.4}{}", state.step, m.mae, m.rmse, m.rel_mae, foreign_note(&foreign));
                if state.best_mae.is_none_or(|(b, _)| m.mae < b) && m.mae.is_finite() {
                    state.best_mae = Some((m.mae, state.step));
                    checkpoint::save_checkpoint(&run_dir, "best", &checked, None, model_config, &optim, &state, &run_toml)?;
                }
            }
            plot_curves(&log_path, &run_dir.join("loss.svg"))?;
        }
        if state.step.is_multiple_of(config.train.checkpoint_every) || last_step || stopping {
            if let Some(name) = write_step_checkpoint(&ckpt_dir, &model, &average, model_config, &optim, &state, &run_toml, config)? {
                info!("step {}/{total}: checkpoint {} (loss {loss_value:.4}, {speed:.1} samples/s)", state.step, name.display());
            }
        }
        if out_of_time {
            info!("time budget of {} min reached at step {}", config.train.max_minutes.unwrap_or(0.0), state.step);
            break;
        }
    }
    bar.finish_and_clear();
    // The last step's checkpoint is written: a stop now skips only the
    // final measurements, which a resume at the end repeats.
    if options.stop.is_requested() {
        return Err(stop_here(&ckpt_dir, state.step, first_step, || {
            write_step_checkpoint(&ckpt_dir, &model, &average, model_config, &optim, &state, &run_toml, config)
        })?);
    }
    let checked = validated(&model, &average);
    let final_validation = validate(&checked, val, val_iterations);
    let final_foreign = validate_foreign(&checked, val, val_iterations);
    let best_validation = match state.best_mae {
        Some((_, step)) if step == state.step => final_validation.clone().map(|m| (step, m)),
        // From the saved weights: the run may have been resumed after it.
        Some((_, step)) => match checkpoint::load_checkpoint_model(&run_dir.join("best"), model_config, &device) {
            Ok(best) => validate(&best, val, val_iterations).map(|m| (step, m)),
            Err(e) => {
                warn!("the best checkpoint could not be re-measured: {}", crate::error::one_line(&e));
                None
            }
        },
        None => None,
    };
    Ok(TrainReport {
        steps: state.step,
        seconds: start.elapsed().as_secs_f64(),
        skipped_steps: state.skipped_steps,
        first_loss,
        last_loss,
        initial_validation,
        final_validation,
        initial_foreign,
        final_foreign,
        best_validation,
        oracle_constant: oracle_constant(val),
        run_dir,
    })
}

/// Writes the step checkpoint of `state.step` (with the average, if any)
/// and prunes the older ones; `None`, with a warning, when the weights are
/// no longer finite.
#[allow(clippy::too_many_arguments)]
fn write_step_checkpoint(
    ckpt_dir: &Path,
    model: &RamDepth,
    average: &Option<WeightAverage>,
    model_config: &RamDepthConfig,
    optim: &ModuleOptimizer,
    state: &TrainState,
    run_toml: &str,
    config: &RunConfig,
) -> Result<Option<PathBuf>, TrainError> {
    if !weights_finite(model) {
        warn!("step {}: the weights are no longer finite; no checkpoint written", state.step);
        return Ok(None);
    }
    let averaged = average.as_ref().map(|a| a.averaged(model));
    let name = checkpoint::step_name(state.step);
    let path = checkpoint::save_checkpoint(ckpt_dir, &name, model, averaged.as_ref(), model_config, optim, state, run_toml)?;
    checkpoint::prune(ckpt_dir, config.train.keep_last)?;
    Ok(Some(path))
}

/// A requested stop at `step`: its checkpoint, written by `save` unless one
/// is there already (written by this step, or the one resumed from) or no
/// step ran in this process (`step == first_step`).
fn stop_here(ckpt_dir: &Path, step: usize, first_step: usize, save: impl FnOnce() -> Result<Option<PathBuf>, TrainError>) -> Result<TrainError, TrainError> {
    let newest = checkpoint::step_checkpoints(ckpt_dir).pop();
    let at_step = newest.as_ref().filter(|c| c.file_name().is_some_and(|n| *n == *checkpoint::step_name(step)));
    let checkpoint = match at_step {
        Some(c) => Some(c.clone()),
        None if step == first_step => newest,
        // Weights no longer finite are not saved: the newest is then where to resume.
        None => save()?.or_else(|| checkpoint::step_checkpoints(ckpt_dir).pop()),
    };
    info!("stopped on request at step {step}{}", checkpoint.as_ref().map_or(String::new(), |c| format!("; checkpoint {}", c.display())));
    Ok(TrainError::Stopped { step, checkpoint })
}

fn foreign_note(foreign: &Option<DepthMetrics>) -> String {
    foreign.as_ref().map_or(String::new(), |f| format!(" (foreign sources: MAE {:.4}, rel. {:.4})", f.mae, f.rel_mae))
}

/// After a run of non-finite steps: saves the weights of the last finite
/// step as `last-finite` if they are finite and validate to a finite error,
/// else names the newest step checkpoint that does; `None` if none does.
#[allow(clippy::too_many_arguments)]
fn keep_last_finite(
    run_dir: &Path,
    good: &RamDepth,
    device: &Device,
    model_config: &RamDepthConfig,
    optim: &ModuleOptimizer,
    state: &TrainState,
    run_toml: &str,
    val: &[ValSample],
    val_iterations: usize,
) -> Result<Option<PathBuf>, TrainError> {
    let sound = |m: &RamDepth| weights_finite(m) && validate(m, val, val_iterations).is_none_or(|v| v.mae.is_finite());
    if sound(good) {
        return checkpoint::save_checkpoint(run_dir, "last-finite", good, None, model_config, optim, state, run_toml).map(Some);
    }
    for ckpt in checkpoint::step_checkpoints(&run_dir.join("checkpoints")).into_iter().rev() {
        if checkpoint::load_checkpoint_model(&ckpt, model_config, device).is_ok_and(|m| sound(&m)) {
            return Ok(Some(ckpt));
        }
    }
    Ok(None)
}

/// The oracle-constant reference over the validation samples.
pub fn oracle_constant(val: &[ValSample]) -> Option<DepthMetrics> {
    let per_image: Vec<DepthMetrics> = val.iter().filter_map(|s| oracle_constant_metrics(&s.gt)).collect();
    MetricsMean::over(&per_image)
}
