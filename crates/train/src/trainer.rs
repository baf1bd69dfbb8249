//! The training loop: a custom loop rather than burn-train's `Learner`,
//! because every step needs the global-norm clipping with the pre-clip norm
//! logged, non-finite steps skipped and counted, and a resume that restores
//! the data order from the step alone; the loop stays readable in one screen.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use ramdepth_model::{RamDepth, RamDepthConfig, Upsampling, Views};
use serde::Serialize;

use crate::checkpoint::{self, TrainState};
use crate::clip::clip_global_norm;
use crate::config::RunConfig;
use crate::ema::WeightAverage;
use crate::error::TrainError;
use crate::metrics::{image_metrics, oracle_constant_metrics, DepthMetrics, MetricsMean};
use crate::plot::plot_curves;
use crate::sequence_loss;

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
    /// Hide the progress bar (tests, logs).
    pub quiet: bool,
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

/// Trains as `config` says. Validation samples are inferred on the inner
/// (non-autodiff) device of `device`.
pub fn train(
    config: &RunConfig,
    model_config: &RamDepthConfig,
    source: &mut dyn BatchSource,
    val: &[ValSample],
    options: &StartOptions,
) -> Result<TrainReport, TrainError> {
    if config.device == "ndarray" && !model_config.convex_upsampling {
        return Err(TrainError::NoBilinearBackward);
    }
    let device = config.inner_device()?.autodiff();
    let run_dir = config.run_dir();
    let ckpt_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).map_err(TrainError::io("creating", &ckpt_dir))?;
    let run_toml = config.to_toml();
    let run_config = run_dir.join("config.toml");
    std::fs::write(&run_config, &run_toml).map_err(TrainError::io("writing", &run_config))?;

    device.seed(config.seed);
    let mut model = model_config.init(&device);
    let mut optim = optimizer(config);
    let mut state = TrainState { step: 0, seed: config.seed, best_mae: None, skipped_steps: 0 };
    let latest = checkpoint::step_checkpoints(&ckpt_dir).pop();
    let mut resumed_average = None;
    match (&latest, options.resume, &options.init) {
        (Some(ckpt), true, _) => {
            model = checkpoint::load_checkpoint_model(ckpt, model_config, &device)?;
            resumed_average = checkpoint::load_checkpoint_average(ckpt, model_config, &device)?;
            (optim, state) = checkpoint::load_checkpoint_state(ckpt, optim)?;
        }
        (None, true, _) => return Err(TrainError::NothingToResume { dir: ckpt_dir }),
        (Some(ckpt), false, _) => return Err(TrainError::RunExists { run_dir, checkpoint: ckpt.clone() }),
        (None, false, Some(init)) => model = init.clone(),
        (None, false, None) => {}
    }
    // A run resumed from a checkpoint without an average starts one there.
    let mut average = config.train.ema_decay.map(|d| WeightAverage::new(resumed_average.as_ref().unwrap_or(&model), d));
    // What validation sees and `best` keeps: the average when there is one.
    let validated = |model: &RamDepth, average: &Option<WeightAverage>| match average {
        Some(a) => a.averaged(model),
        None => model.valid(),
    };

    let log_path = run_dir.join("metrics.jsonl");
    let mut log = OpenOptions::new().create(true).append(true).open(&log_path).map_err(TrainError::io("opening", &log_path))?;
    let val_iterations = config.data.val_iterations.unwrap_or(10 * config.data.sources);
    let initial_validation = if state.step == 0 { validate(&model, val, val_iterations) } else { None };
    let initial_foreign = if state.step == 0 { validate_foreign(&model, val, val_iterations) } else { None };
    if let Some(m) = &initial_validation {
        writeln!(log, "{}", serde_json::json!({"step": 0, "val": m, "val_foreign": initial_foreign})).ok();
    }

    let total = config.train.steps;
    let end = options.stop_after.map_or(total, |s| s.min(total));
    let bar = if options.quiet { ProgressBar::hidden() } else { ProgressBar::new(total as u64) };
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]").expect("template"));
    bar.set_position(state.step as u64);
    let (mut first_loss, mut last_loss, mut nonfinite_run) = (None, None, 0usize);
    let start = Instant::now();
    let deadline = config.train.max_minutes.map(|m| m * 60.0);
    let gamma = config.optim.gamma as f32;
    let batch_items = config.train.batch_size as f64;
    let first_step = state.step;
    bar.reset_eta();

    while state.step < end {
        let step = state.step;
        let lr = config.schedule.lr(config.optim.lr, step, total);
        let batch = source.batch(step, &device)?;
        let prediction = model.forward(&batch.views, config.data.iterations, Upsampling::EveryIteration);
        let loss = sequence_loss(&prediction.depths, batch.gt, gamma);
        let loss_value = loss.clone().into_scalar::<f32>() as f64;
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let norm = clip_global_norm(&model, &mut grads, config.optim.clip_norm);
        let finite = loss_value.is_finite() && norm.is_finite();
        if finite {
            model = optim.step(lr, model, grads);
            if let Some(a) = &mut average {
                a.update(&model);
            }
            nonfinite_run = 0;
            first_loss.get_or_insert(loss_value);
            last_loss = Some(loss_value);
        } else {
            state.skipped_steps += 1;
            nonfinite_run += 1;
            bar.println(format!("warning: step {step}: non-finite loss {loss_value} or gradient norm {norm}; step skipped"));
            if nonfinite_run >= config.train.max_nonfinite {
                let last_checkpoint = checkpoint::step_checkpoints(&ckpt_dir).pop();
                return Err(TrainError::NonFinite { count: nonfinite_run, last_checkpoint });
            }
        }
        state.step += 1;
        let elapsed = start.elapsed().as_secs_f64();
        if state.step.is_multiple_of(config.train.log_every) || !finite {
            let line = LogLine { step: state.step, loss: finite.then_some(loss_value), lr, grad_norm: norm, seconds: elapsed, skipped: !finite };
            writeln!(log, "{}", serde_json::to_string(&line).expect("log line")).ok();
        }
        bar.set_position(state.step as u64);
        bar.set_message(format!(
            "loss {loss_value:.4} lr {lr:.1e} |g| {norm:.3} {:.1} samples/s",
            (state.step - first_step) as f64 * batch_items / elapsed.max(1e-9)
        ));

        let out_of_time = deadline.is_some_and(|d| elapsed >= d);
        let last_step = state.step == end || out_of_time;
        if state.step.is_multiple_of(config.train.val_every) || last_step {
            let checked = validated(&model, &average);
            if let Some(m) = validate(&checked, val, val_iterations) {
                let foreign = validate_foreign(&checked, val, val_iterations);
                writeln!(log, "{}", serde_json::json!({"step": state.step, "seconds": elapsed, "val": m, "val_foreign": foreign})).ok();
                let control = foreign.map_or(String::new(), |f| format!(" (foreign sources: MAE {:.4}, rel. {:.4})", f.mae, f.rel_mae));
                bar.println(format!("step {}: validation MAE {:.4} RMSE {:.4} rel. {:.4}{control}", state.step, m.mae, m.rmse, m.rel_mae));
                if state.best_mae.is_none_or(|(b, _)| m.mae < b) {
                    state.best_mae = Some((m.mae, state.step));
                    checkpoint::save_checkpoint(&run_dir, "best", &checked, None, model_config, &optim, &state, &run_toml)?;
                }
            }
            plot_curves(&log_path, &run_dir.join("loss.svg"))?;
        }
        if state.step.is_multiple_of(config.train.checkpoint_every) || last_step {
            let averaged = average.as_ref().map(|a| a.averaged(&model));
            checkpoint::save_checkpoint(&ckpt_dir, &checkpoint::step_name(state.step), &model, averaged.as_ref(), model_config, &optim, &state, &run_toml)?;
            checkpoint::prune(&ckpt_dir, config.train.keep_last)?;
        }
        if out_of_time {
            bar.println(format!("time budget of {} min reached at step {}", config.train.max_minutes.unwrap_or(0.0), state.step));
            break;
        }
    }
    bar.finish_and_clear();
    let checked = validated(&model, &average);
    let final_validation = validate(&checked, val, val_iterations);
    let final_foreign = validate_foreign(&checked, val, val_iterations);
    let best_validation = match state.best_mae {
        Some((_, step)) if step == state.step => final_validation.clone().map(|m| (step, m)),
        // From the saved weights: the run may have been resumed after it.
        Some((_, step)) => {
            let best = checkpoint::load_checkpoint_model(&run_dir.join("best"), model_config, &device)?;
            validate(&best, val, val_iterations).map(|m| (step, m))
        }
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

/// The oracle-constant reference over the validation samples.
pub fn oracle_constant(val: &[ValSample]) -> Option<DepthMetrics> {
    let per_image: Vec<DepthMetrics> = val.iter().filter_map(|s| oracle_constant_metrics(&s.gt)).collect();
    MetricsMean::over(&per_image)
}
