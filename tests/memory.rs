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

#[test]
fn inference_memory_does_not_grow_with_iterations() {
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
