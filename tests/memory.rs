//! Inference on a plain (non-autodiff) device keeps no graph across
//! iterations: peak memory over 40 iterations is that of 5 (within a margin
//! far below what 35 retained iterations would cost).
//!
//! A test binary of its own, so that no other test shares the process whose
//! peak resident set it reads.

use burn::tensor::Device;
use ramdepth_model::RamDepthConfig;
use ramdepth_tests::random_views;

fn reset_peak() {
    std::fs::write("/proc/self/clear_refs", "5").expect("Linux /proc/self/clear_refs");
}

fn peak_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = status.lines().find_map(|l| l.strip_prefix("VmHWM:")).unwrap().trim().trim_end_matches("kB").trim().parse().unwrap();
    kb / 1024.0
}

/// One measurement at a time: the peak is the process's.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn inference_memory_does_not_grow_with_iterations() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let model = RamDepthConfig::paper().init(&device);
    let views = random_views(2, 256, 320, &device);
    // Warm-up so that allocator pools exist before measuring.
    let _ = model.infer(&views, 5).depth().into_data();
    reset_peak();
    let _ = model.infer(&views, 5).depth().into_data();
    let short = peak_mib();
    reset_peak();
    let _ = model.infer(&views, 40).depth().into_data();
    let long = peak_mib();
    // One iteration's activations at 32×40 are ≈ 15 MiB for the paper
    // config; keeping 35 more would add ≈ 500 MiB.
    assert!(long - short < 100.0, "peak grew from {short:.0} MiB (5 iterations) to {long:.0} MiB (40)");
}

fn resident_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = status.lines().find_map(|l| l.strip_prefix("VmRSS:")).unwrap().trim().trim_end_matches("kB").trim().parse().unwrap();
    kb / 1024.0
}

/// The memory estimate that refuses oversized runs and predictions
/// (`ramdepth_runtime::memory`) against the measured rise of the peak
/// resident set, each case measured once in a fresh shape: it must not
/// fall short of the measurement, nor exceed eight times it (plus 64 MiB of
/// fixed costs). It is meant to refuse what cannot fit, leaning high; the
/// figures it printed at `88ec636` are in BENCHMARKS.md ("Peak memory").
#[test]
fn the_memory_estimate_covers_the_measured_peak() {
    use burn::module::Module;
    use ramdepth_model::Upsampling;
    use ramdepth_runtime::memory::{estimate_bytes, Work};
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let cases = [
        ("tiny, training, 192×256, 2 sources, 8 iterations", RamDepthConfig::tiny(), 192, 256, 2, 8, Work::Training),
        ("paper, inference, 384×512, 2 sources, 10 iterations", RamDepthConfig::paper(), 384, 512, 2, 10, Work::Inference),
        ("paper, training, 128×160, 2 sources, 6 iterations", RamDepthConfig::paper(), 128, 160, 2, 6, Work::Training),
    ];
    for (what, cfg, h, w, sources, iterations, work) in cases {
        let device = if work == Work::Training { Device::flex().autodiff() } else { Device::flex() };
        let model = cfg.init(&device);
        let views = random_views(sources, h, w, &device);
        let base = resident_mib();
        reset_peak();
        match work {
            Work::Inference => {
                let _ = model.infer(&views, iterations).depth().into_data();
            }
            Work::Training => {
                let p = model.forward(&views, iterations, Upsampling::EveryIteration);
                let loss = p.depths.into_iter().map(|d| d.abs().mean()).reduce(|a, b| a + b).unwrap();
                let _ = loss.backward();
            }
        }
        let used = peak_mib() - base;
        let estimate = estimate_bytes(&cfg, h, w, sources, iterations, 1, work) as f64 / (1u64 << 20) as f64;
        eprintln!("{what}: measured {used:.0} MiB, estimated {estimate:.0} MiB ({} parameters)", model.num_params());
        assert!(estimate >= used, "{what}: the estimate {estimate:.0} MiB falls short of the measured {used:.0} MiB");
        assert!(estimate <= 8.0 * used + 64.0, "{what}: the estimate {estimate:.0} MiB is over eight times the measured {used:.0} MiB");
    }
}
