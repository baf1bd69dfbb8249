//! Loading throughput: BlendedMVS layout at 768×576, reference + 4 sources,
//! written by the synthetic writer into a temp dir, read back with 1 and 2
//! workers through the paper config's training pipeline (resize to the
//! training size, fit to a multiple of 8, pose normalisation), with and
//! without mirroring and colour jitter; then where one sample's time goes,
//! and the time to write the default synthetic dataset of each format.
//! Run: `cargo bench --workspace --profile dev --bench loading` (the
//! release profile would rebuild all of burn); `taskset -c 0` in front
//! gives the figures of one core.

use std::time::Instant;

use burn::tensor::Device;
use ramdepth_data::{BlendedMvs, BlendedMvsOptions, ColorJitter, Fit, LoaderConfig, MultiViewBatcher, MultiViewDataset, Pipeline, SampleLoader, Split};
use ramdepth_synth::{Format, SceneKind, SynthConfig};

const WIDTH: usize = 768;
const HEIGHT: usize = 576;

/// The paper config's training pipeline (`configs/blendedmvs.toml`), with
/// `flip` and `color_jitter` as `augment` says.
fn paper_pipeline(augment: bool) -> Pipeline {
    Pipeline {
        resize: Some((WIDTH, HEIGHT)),
        random_crop: None,
        flip: augment,
        color_jitter: augment.then(|| ColorJitter::new(0.2)),
        fit_multiple: Some((8, Fit::Crop)),
        normalise_poses: true,
    }
}

fn main() {
    // As the `ramdepth` binary does (`RAMDEPTH_BENCH_ALLOCATOR=default` leaves glibc's defaults).
    if std::env::var("RAMDEPTH_BENCH_ALLOCATOR").as_deref() != Ok("default") {
        ramdepth_runtime::allocator::keep_freed_memory();
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let config = SynthConfig {
        scenes: 2,
        views: 5,
        width: WIDTH,
        height: HEIGHT,
        seed: 1,
        kind: SceneKind::Room,
        scale_range: None,
        // Anti-aliasing does not change what loading costs.
        supersample: 1,
        ..SynthConfig::default()
    };
    let start = Instant::now();
    let summary = ramdepth_synth::write_dataset(Format::BlendedMvs, &config, dir.path()).expect("synthetic BlendedMVS");
    println!("generated {} views at {WIDTH}×{HEIGHT} in {:.1} s ({} files)", summary.views, start.elapsed().as_secs_f64(), summary.files);
    let open = || BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).expect("open");
    let samples = open().len();
    let epochs = 4;
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    println!("{samples} samples (1 reference + 4 sources each), {epochs} timed epochs per row after one warm-up epoch, {cores} cores available\n");
    println!("| workers | {:<75} | samples/s |", "what");
    println!("|--------:|{}|----------:|", "-".repeat(77));
    let device = Device::flex();
    // What training batches with: for a GPU, 8-bit images normalised on the
    // device (here flex's work on the consumer thread); for the CPU,
    // images normalised by the workers.
    let (gpu, cpu) = (MultiViewBatcher::training(false), MultiViewBatcher::training(true));
    struct Row<'a> {
        what: &'static str,
        pipeline: Option<bool>,
        batcher: Option<&'a MultiViewBatcher>,
        tensors: bool,
    }
    let rows = [
        Row { what: "decode to samples", pipeline: None, batcher: None, tensors: false },
        Row { what: "+ paper pipeline + host batch, 8-bit (for a GPU)", pipeline: Some(false), batcher: Some(&gpu), tensors: false },
        Row { what: "+ paper pipeline + flex tensors from 8-bit", pipeline: Some(false), batcher: Some(&gpu), tensors: true },
        Row { what: "+ paper pipeline + flex tensors, normalised by the workers", pipeline: Some(false), batcher: Some(&cpu), tensors: true },
        Row { what: "+ paper pipeline, flip, colour jitter + flex tensors, workers' normalisation", pipeline: Some(true), batcher: Some(&cpu), tensors: true },
    ];
    for workers in [1, 2] {
        for row in &rows {
            let cfg = LoaderConfig { batch_size: 1, workers, shuffle: true, seed: 0, drop_last: false, prefetch: 4 };
            let loader = SampleLoader::new(open(), row.pipeline.map_or_else(Pipeline::default, paper_pipeline), cfg);
            let batcher = row.batcher.unwrap_or(&gpu);
            // One untimed epoch first: file cache and allocator warm-up.
            for b in loader.epoch_host(epochs, batcher) {
                b.expect("warm-up");
            }
            let start = Instant::now();
            let mut n = 0;
            for epoch in 0..epochs {
                n += match (row.batcher.is_some(), row.tensors) {
                    (false, _) => loader.epoch_samples(epoch).map(|b| b.expect("samples").len()).sum::<usize>(),
                    (_, false) => loader.epoch_host(epoch, batcher).map(|b| b.expect("host batch").ids.len()).sum::<usize>(),
                    (_, true) => loader.epoch(epoch, batcher, &device).map(|b| b.expect("batch").ids.len()).sum::<usize>(),
                };
            }
            let rate = n as f64 / start.elapsed().as_secs_f64();
            println!("| {workers:>7} | {:<75} | {rate:>9.1} |", row.what);
        }
    }
    // Where the time goes, on one thread.
    let ds = open();
    let pipeline = paper_pipeline(false);
    let t = Instant::now();
    let raw: Vec<_> = (0..samples).map(|i| ds.sample(i).expect("sample")).collect();
    let load_ms = t.elapsed().as_secs_f64() * 1e3 / samples as f64;
    let t = Instant::now();
    let transformed: Vec<_> =
        raw.into_iter().enumerate().map(|(i, s)| pipeline.apply(s, &mut ramdepth_data::loader::sample_rng(0, 0, i)).expect("pipeline")).collect();
    let pipe_ms = t.elapsed().as_secs_f64() * 1e3 / samples as f64;
    let t = Instant::now();
    let hosts: Vec<_> = transformed.iter().map(|s| gpu.prepare(std::slice::from_ref(s)).expect("prepare")).collect();
    let prep_ms = t.elapsed().as_secs_f64() * 1e3 / samples as f64;
    let t = Instant::now();
    let n_tensors = hosts.into_iter().fold(0, |n, h| {
        drop(h.to_tensors(&device));
        n + 1
    });
    let tensor_ms = t.elapsed().as_secs_f64() * 1e3 / n_tensors as f64;
    println!(
        "\nper sample on one thread: load {load_ms:.1} ms, paper pipeline {pipe_ms:.1} ms, 8-bit host batch {prep_ms:.1} ms, to normalised flex tensors {tensor_ms:.1} ms"
    );
    let default = SynthConfig::default();
    println!(
        "\ndefault synthetic dataset ({} scenes × {} views, {}×{}, {}×{} samples a pixel), generate + write:\n",
        default.scenes, default.views, default.width, default.height, default.supersample, default.supersample
    );
    println!("| format     | seconds | views |");
    println!("|------------|--------:|------:|");
    for format in [Format::BlendedMvs, Format::Dtu, Format::TartanAir, Format::UnrealStereo4k] {
        let out = tempfile::tempdir().expect("temp dir");
        let s = ramdepth_synth::write_dataset(format, &default, out.path()).expect("synthetic dataset");
        println!("| {:<10} | {:>7.2} | {:>5} |", format.name(), s.seconds, s.views);
    }
}
