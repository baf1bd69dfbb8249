//! Does training teach matching? (BENCHMARKS.md, "Learning experiments".)
//! Trains the tiny model on [`PlaneStereo`]: a random texture on a plane at
//! a random depth, a unit-baseline stereo pair, so that only the disparity
//! tells the depth.
//! Validation runs with the true source and with another plane's; the curve
//! goes to `runs/plane-stereo/metrics.jsonl` and `loss.svg`.
//!
//! `cargo bench --workspace --profile dev --bench matching`
//! (`RAMDEPTH_MATCHING=steps,HxW,iterations[,MODEL_KEY=VALUE...]`, default
//! `1500,96x128,8`; e.g. `…,deformable=false` for the fixed-grid ablation).

mod plane_stereo;

use std::path::Path;

use burn::tensor::Device;
use ramdepth_train::config::RunConfig;
use ramdepth_train::trainer::{train, StartOptions};

use plane_stereo::PlaneStereo;

fn main() {
    ramdepth_runtime::join_cpu_pool();
    let s = std::env::var("RAMDEPTH_MATCHING").unwrap_or_else(|_| "1500,96x128,8".into());
    let parts: Vec<&str> = s.split(',').collect();
    let steps: usize = parts[0].parse().expect("steps");
    let (h, w) = parts[1].split_once('x').expect("HxW");
    let (h, w): (usize, usize) = (h.parse().unwrap(), w.parse().unwrap());
    let iterations: usize = parts[2].parse().expect("iterations");
    let overrides: String = parts[3..].iter().map(|kv| format!("{kv}\n")).collect();
    let name = if parts.len() > 3 { format!("plane-stereo-{}", parts[3..].join("-").replace('=', "-")) } else { "plane-stereo".into() };
    let toml = format!(
        r#"
name = "{name}"
output_dir = "{runs}"
[model]
preset = "tiny"
{overrides}[data]
kind = "unreal"
root = "(generated in memory)"
height = {h}
width = {w}
sources = 1
iterations = {iterations}
val_iterations = {iterations}
val_foreign = true
[optim]
lr = 4e-4
[schedule]
kind = "warmup_cosine"
warmup = 100
final_fraction = 0.05
[train]
steps = {steps}
val_every = {val}
checkpoint_every = {steps}
keep_last = 1
log_every = 10
"#,
        val = (steps / 10).max(1),
        runs = concat!(env!("CARGO_MANIFEST_DIR"), "/../../runs"),
    );
    let config = RunConfig::from_toml(&toml, Path::new("plane-stereo (bench)")).expect("config");
    let model_config = config.model.resolve().expect("model");
    let device = Device::flex();
    let mut source = PlaneStereo::new(h, w, 0);
    let val = source.validation(16, &device);
    let _ = std::fs::remove_dir_all(config.run_dir());
    let report = train(&config, &model_config, &mut source, &val, &StartOptions::default()).expect("training");
    let rel = |m: &Option<ramdepth_train::metrics::DepthMetrics>| m.as_ref().map_or(f64::NAN, |m| m.rel_mae);
    println!("{steps} steps at {h}x{w}, {iterations} iterations, in {:.0} s", report.seconds);
    println!("| | true source | foreign source |\n|---|---|---|");
    println!("| untrained | {:.3} | {:.3} |", rel(&report.initial_validation), rel(&report.initial_foreign));
    println!("| trained | {:.3} | {:.3} |", rel(&report.final_validation), rel(&report.final_foreign));
    // Monocular bound: one depth for every plane, the best such constant.
    let depths: Vec<f64> = val.iter().map(|v| f64::from(v.gt[0])).collect();
    let best =
        (1..=400).map(|k| k as f64 * 0.025).map(|c| depths.iter().map(|z| (c - z).abs() / z).sum::<f64>() / depths.len() as f64).fold(f64::INFINITY, f64::min);
    println!("| best single constant (monocular bound) | {best:.3} | |");
    println!("curve: {}/metrics.jsonl", config.run_dir().display());
}
