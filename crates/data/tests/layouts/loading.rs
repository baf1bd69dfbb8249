//! Batching and loading: tensors of the right shapes and content, seeded
//! deterministic order and augmentation whatever the number of workers,
//! and burn's own DataLoaderBuilder on these datasets.

use crate::common::*;
use burn::data::dataloader::DataLoaderBuilder;
use burn::tensor::Device;
use ramdepth_data::{
    samples_in_order, BlendedMvs, BlendedMvsOptions, Fit, LoaderConfig, MultiViewBatcher, MultiViewDataset, Pipeline, SampleLoader, Split, TartanAir,
    TartanAirOptions,
};
use ramdepth_synth::Format;

fn host<const D: usize>(t: &burn::tensor::Tensor<D>) -> Vec<f32> {
    t.to_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn dataset() -> (tempfile::TempDir, BlendedMvs) {
    let dir = tempfile::tempdir().unwrap();
    write(Format::BlendedMvs, &small(2, 5, 40, 30), dir.path());
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    (dir, ds)
}

fn training_pipeline() -> Pipeline {
    Pipeline {
        resize: None,
        random_crop: Some((24, 16)),
        flip: true,
        color_jitter: Some(ramdepth_data::ColorJitter::new(0.3)),
        fit_multiple: Some((8, Fit::Crop)),
        normalise_poses: true,
    }
}

#[test]
fn batches_hold_the_samples() {
    let (_dir, ds) = dataset();
    let device = Device::flex();
    let s0 = ds.sample(0).unwrap();
    let s1 = ds.sample(1).unwrap();
    let batch = MultiViewBatcher::default().try_batch(&[s0.clone(), s1.clone()], &device).unwrap();
    assert_eq!(batch.reference.dims(), [2, 3, 30, 40]);
    assert_eq!(batch.sources.dims(), [2, 4, 3, 30, 40]);
    assert_eq!(batch.intrinsics.dims(), [2, 5, 3, 3]);
    assert_eq!(batch.poses.dims(), [2, 4, 4, 4]);
    assert_eq!(batch.depth.dims(), [2, 1, 30, 40]);
    assert_eq!(batch.valid.dims(), [2, 1, 30, 40]);
    assert_eq!(batch.ids, vec![s0.id.clone(), s1.id.clone()]);
    let poses = host(&batch.poses);
    let want = s1.poses()[2];
    for r in 0..4 {
        for c in 0..4 {
            assert!((f64::from(poses[16 * (4 + 2) + 4 * r + c]) - want[r][c]).abs() < 1e-5);
        }
    }
    let sources = host(&batch.sources);
    let g = (s1.sources[3].at(1, 7, 5) - 0.456) / 0.224;
    assert!((sources[((4 + 3) * 3 + 1) * 1200 + 5 * 40 + 7] - g).abs() < 1e-5, "ImageNet-normalised source");
    let valid = host(&batch.valid);
    let depth = host(&batch.depth);
    assert!(valid.iter().zip(&depth).all(|(&v, &d)| (v == 1.0) == (d > 0.0)));
    assert_eq!(host(&batch.intrinsics)[9 * 5], s1.intrinsics[0][0][0] as f32);
}

#[test]
fn order_and_crops_are_deterministic_for_a_seed_whatever_the_workers() {
    let (dir, _) = dataset();
    let run = |workers: usize, seed: u64, epoch: u64| {
        let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
        let config = LoaderConfig { batch_size: 3, workers, shuffle: true, seed, drop_last: false, prefetch: 2 };
        let loader = SampleLoader::new(ds, training_pipeline(), config);
        assert_eq!(loader.num_batches(), 4);
        loader.epoch_samples(epoch).map(|b| b.unwrap()).collect::<Vec<_>>()
    };
    let inline = run(0, 7, 0);
    assert_eq!(inline.iter().map(Vec::len).collect::<Vec<_>>(), [3, 3, 3, 1]);
    assert!(inline.iter().flatten().all(|s| (s.width(), s.height()) == (24, 16)));
    assert_eq!(run(1, 7, 0), inline, "1 worker = inline");
    assert_eq!(run(2, 7, 0), inline, "2 workers = inline");
    let ids = |b: &Vec<Vec<ramdepth_data::MultiViewSample>>| b.iter().flatten().map(|s| s.id.clone()).collect::<Vec<_>>();
    assert_ne!(ids(&run(2, 8, 0)), ids(&inline), "another seed, another order");
    assert_ne!(ids(&run(0, 7, 1)), ids(&inline), "another epoch, another order");
    let mut sorted = ids(&inline);
    sorted.sort_by_key(|id| (id.scene.clone(), id.reference.index));
    sorted.dedup();
    assert_eq!(sorted.len(), 10, "an epoch is a permutation");
    // Pose normalisation reported its scale.
    assert!(inline.iter().flatten().all(|s| s.scale > 0.0 && s.scale != 1.0));
}

#[test]
fn tensor_batches_from_the_loader_with_workers() {
    let (dir, _) = dataset();
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    let config = LoaderConfig { batch_size: 4, workers: 2, shuffle: true, seed: 1, drop_last: true, prefetch: 1 };
    let loader = SampleLoader::new(ds, training_pipeline(), config);
    let device = Device::flex();
    let batcher = MultiViewBatcher::default();
    let batches: Vec<_> = loader.epoch(0, &batcher, &device).map(|b| b.unwrap()).collect();
    assert_eq!(batches.len(), 2, "10 samples, batches of 4, last dropped");
    assert!(batches.iter().all(|b| b.reference.dims() == [4, 3, 16, 24] && b.scales.len() == 4));
    // Dropping an iterator early stops its workers (no hang).
    let mut it = loader.epoch_samples(1);
    assert!(it.next().unwrap().is_ok());
    drop(it);
}

#[test]
fn burn_dataloader_builder_works_with_these_datasets() {
    let dir = tempfile::tempdir().unwrap();
    write(Format::TartanAir, &small(1, 8, 32, 24), dir.path());
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    let n = MultiViewDataset::len(&ds);
    let loader = DataLoaderBuilder::new(MultiViewBatcher::default()).batch_size(2).shuffle(3).num_workers(2).set_device(Device::flex()).build(ds);
    assert_eq!(loader.num_items(), n);
    let mut seen = 0;
    for batch in loader.iter() {
        let batch = batch.unwrap();
        assert_eq!(batch.sources.dims()[1..], [4, 3, 24, 32]);
        seen += batch.ids.len();
    }
    assert_eq!(seen, n);
}

#[test]
fn plain_iteration_is_in_index_order() {
    let (_dir, ds) = dataset();
    let ids: Vec<_> = samples_in_order(&ds).map(|s| s.unwrap().id).collect();
    assert_eq!(ids, (0..ds.len()).map(|i| ds.sample_id(i)).collect::<Vec<_>>());
}

/// A run resumed part way through an epoch gets the rest of it from the
/// workers: from batch k on, the batches the whole epoch has there.
#[test]
fn an_epoch_from_a_later_batch_is_the_rest_of_the_epoch() {
    let (dir, _) = dataset();
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)).unwrap();
    let config = LoaderConfig { batch_size: 3, workers: 2, shuffle: true, seed: 5, drop_last: false, prefetch: 2 };
    let loader = SampleLoader::new(ds, training_pipeline(), config);
    let batcher = MultiViewBatcher::default();
    let whole: Vec<_> = loader.epoch_host(2, &batcher).map(|b| b.unwrap()).collect();
    assert_eq!(whole.len(), 4);
    for first in [1, 3, 4] {
        let rest: Vec<_> = loader.epoch_host_from(2, first, &batcher).map(|b| b.unwrap()).collect();
        assert_eq!(rest, whole[first..], "from batch {first}");
    }
}
