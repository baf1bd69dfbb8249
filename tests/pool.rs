//! `join_cpu_pool` (its own test binary: it sets process-wide state, rayon's
//! global pool, which must not be started before it runs).

use burn::tensor::{Device, Distribution, Tensor};
use ramdepth_model::RamDepthConfig;
use ramdepth_runtime::join_cpu_pool;
use ramdepth_tests::random_views;

#[test]
fn the_calling_thread_joins_the_pool_and_results_do_not_change() {
    assert_eq!(rayon::current_thread_index(), None, "not a pool thread before");
    assert!(join_cpu_pool(), "the first call builds the global pool");
    assert_eq!(rayon::current_thread_index(), Some(0), "the calling thread is the pool's thread 0");
    assert!(!join_cpu_pool(), "a second call does nothing");
    // Parallel work from this thread and from a thread outside the pool
    // (a data-loader thread, say) completes and agrees: a convolution through
    // the model's shifted GEMMs.
    let device = Device::flex();
    let model = RamDepthConfig::tiny().init(&device);
    let x = Tensor::<4>::random([2, 32, 24, 32], Distribution::Normal(0.0, 1.0), &device);
    let conv = &model.update.corr1;
    let ops = ramdepth_model::Ops::new(&device, burn::tensor::DType::F32, ramdepth_model::Path::Flex).unwrap();
    let run = || ops.conv(conv, x.clone().slice_dim(1, 0..conv.weight.dims()[1]), ramdepth_model::ops::Activation::Identity);
    let inside = run();
    let outside = std::thread::scope(|s| s.spawn(|| run().into_data()).join().unwrap());
    let diff = (inside - Tensor::<4>::from_data(outside, &device)).abs().max().into_scalar::<f32>();
    assert_eq!(diff, 0.0);
    // And a whole inference runs.
    let views = random_views(2, 48, 64, &device);
    let depth = model.infer(&views, 2).depth();
    assert_eq!(depth.dims(), [1, 1, 48, 64]);
    assert!(depth.is_finite().all().into_scalar::<bool>());
}
