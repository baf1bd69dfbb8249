//! Loading throughput: BlendedMVS layout at 768×576, reference + 4 sources,
//! written by the synthetic writer into a temp dir, read back with 1 and 2
//! workers; then the time to write the default synthetic dataset of each
//! format. Run: `cargo bench --workspace --profile dev --bench loading` (the release
//! profile would rebuild all of burn).

use std::time::Instant;

use burn::tensor::Device;
use ramdepth_data::{BlendedMvs, BlendedMvsOptions, LoaderConfig, MultiViewBatcher, MultiViewDataset, Pipeline, SampleLoader, Split};
use ramdepth_synth::{Format, SceneKind, SynthConfig};

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    let config = SynthConfig {
        scenes: 2,
        views: 5,
        width: 768,
        height: 576,
        seed: 1,
        kind: SceneKind::Room,
        scale_range: None,
        // Anti-aliasing does not change what loading costs.
        supersample: 1,
        ..SynthConfig::default()
    };
    let start = Instant::now();
    let summary = ramdepth_synth::write_dataset(Format::BlendedMvs, &config, dir.path()).expect("synthetic BlendedMVS");
    println!("generated {} views at 768×576 in {:.1} s ({} files)", summary.views, start.elapsed().as_secs_f64(), summary.files);
    let open = || BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).expect("open");
    let samples = open().len();
    let epochs = 4;
    println!("{samples} samples (1 reference + 4 sources each), {epochs} timed epochs per row after one warm-up epoch\n");
    println!("| workers | what                              | samples/s |");
    println!("|--------:|-----------------------------------|----------:|");
    let device = Device::flex();
    let batcher = MultiViewBatcher::default();
    for workers in [1, 2] {
        for what in ["decode to samples", "+ host batch", "+ burn tensors (B = 1)"] {
            let cfg = LoaderConfig { batch_size: 1, workers, shuffle: true, seed: 0, drop_last: false, prefetch: 4 };
            let loader = SampleLoader::new(open(), Pipeline::default(), cfg);
            // One untimed epoch first: file cache and allocator warm-up.
            for b in loader.epoch_host(epochs, &batcher) {
                b.expect("warm-up");
            }
            let start = Instant::now();
            let mut n = 0;
            for epoch in 0..epochs {
                match what {
                    "decode to samples" => n += loader.epoch_samples(epoch).map(|b| b.expect("samples").len()).sum::<usize>(),
                    "+ host batch" => n += loader.epoch_host(epoch, &batcher).map(|b| b.expect("host batch").ids.len()).sum::<usize>(),
                    _ => n += loader.epoch(epoch, &batcher, &device).map(|b| b.expect("batch").ids.len()).sum::<usize>(),
                }
            }
            let rate = n as f64 / start.elapsed().as_secs_f64();
            println!("| {workers:>7} | {what:<33} | {rate:>9.1} |");
        }
    }
    // Where the time goes, on one thread.
    let ds = open();
    let t = Instant::now();
    let samples: Vec<_> = (0..samples).map(|i| ds.sample(i).expect("sample")).collect();
    let load_ms = t.elapsed().as_secs_f64() * 1e3 / samples.len() as f64;
    let t = Instant::now();
    let hosts: Vec<_> = samples.iter().map(|s| batcher.prepare(std::slice::from_ref(s)).expect("prepare")).collect();
    let prep_ms = t.elapsed().as_secs_f64() * 1e3 / samples.len() as f64;
    let t = Instant::now();
    let n_tensors = hosts.into_iter().fold(0, |n, h| {
        drop(h.to_tensors(&device));
        n + 1
    });
    let tensor_ms = t.elapsed().as_secs_f64() * 1e3 / n_tensors as f64;
    println!("\nper sample on one thread: load {load_ms:.1} ms, host batch {prep_ms:.1} ms, to normalised tensors {tensor_ms:.1} ms");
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
