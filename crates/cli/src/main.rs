//! `ramdepth`: a thin shell over the library crates.

mod bench;
mod demo;
mod eval;
mod export;
mod log;
mod predict;
mod rank;
mod stop;
mod synth;
mod train;
mod weights;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "ramdepth", version, about = "Range-agnostic multi-view depth (RAMDepth) in Rust")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run an UNTRAINED, randomly initialised model on a generated input and
    /// print depth statistics and the keyframe ranking (a smoke run).
    Demo(demo::Args),
    /// Time the network: inference and one training step.
    Bench(bench::Args),
    /// Train as a TOML run description says (see configs/).
    Train(train::Args),
    /// Evaluate weights with a dataset's protocol (see configs/eval/).
    Eval(eval::Args),
    /// Export weights as interchange safetensors and burnpack; also imports
    /// PyTorch .pth state dicts.
    Export(export::Args),
    /// Depth maps (PFM, EXR, npy, PNG) and a fused point cloud for posed
    /// images: a COLMAP text model or a dataset sample.
    Predict(predict::Args),
    /// Keyframe ranking of a reference's sources; the view-pruning experiment.
    Rank(rank::Args),
    /// Write a synthetic dataset in one of the four real layouts.
    Synth(synth::Args),
}

fn main() {
    // While this is the only thread: libgomp (oneDNN's OpenMP runtime)
    // reads its spin count once, when oneDNN loads, and setting the
    // environment later would race with C code reading it on another thread.
    if std::env::var_os("GOMP_SPINCOUNT").is_none() && std::env::var_os("OMP_WAIT_POLICY").is_none() {
        std::env::set_var("GOMP_SPINCOUNT", ramdepth_kernels::onednn::RECOMMENDED_GOMP_SPINCOUNT);
    }
    // The loader's images and batches reused rather than faulted in afresh
    // for every sample, unless the user tunes glibc's allocator already.
    let tuned = ["GLIBC_TUNABLES", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"].iter().any(|v| std::env::var_os(v).is_some());
    if !tuned {
        ramdepth_runtime::allocator::keep_freed_memory();
    }
    let cli = Cli::parse();
    log::init();
    // A resumed run's optimizer state loads onto burn's default device, the
    // GPU where wgpu is built in (see `checkpoint::load_checkpoint_state`);
    // the CPU needs none and the state moves to the run's device at the next
    // step. Set here, while this is the only thread.
    if std::env::var_os("BURN_DEVICE").is_none() {
        std::env::set_var("BURN_DEVICE", "flex");
    }
    configure_onednn();
    // Before anything runs: the main thread then works in the CPU pool
    // instead of waiting on it.
    ramdepth_runtime::device::join_cpu_pool();
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Export(args) => export::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Rank(args) => rank::run(args),
        Command::Synth(args) => synth::run(args),
    };
    if let Err(e) = result {
        if let Some(stopped) = e.downcast_ref::<stop::Stopped>() {
            eprintln!("{stopped}");
            std::process::exit(stopped.exit_code);
        }
        // The whole chain: what was being done, then each cause.
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// oneDNN as the environment asks, before its first use: `RAMDEPTH_ONEDNN=0`
/// (or `off`) runs the model's own convolutions, `RAMDEPTH_ONEDNN_LIBRARY`
/// names the one library file to load. The libraries read no environment;
/// this is where the binary hands it to them. Loads oneDNN now, while this
/// is the only thread.
fn configure_onednn() {
    use ramdepth_kernels::onednn;
    let disabled = std::env::var("RAMDEPTH_ONEDNN").is_ok_and(|v| v == "0" || v.eq_ignore_ascii_case("off"));
    let library = std::env::var_os("RAMDEPTH_ONEDNN_LIBRARY").map(Into::into);
    // The first call: nothing can have fixed the settings yet.
    let _ = onednn::configure(onednn::Settings { disabled, library });
    let _ = onednn::available();
}
