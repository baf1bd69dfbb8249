//! Multi-threaded, seeded loading.
//!
//! burn's `DataLoaderBuilder` works with these datasets (they implement its
//! `Dataset`, and [`MultiViewBatcher`] its `Batcher`), but its worker threads
//! deliver batches in completion order and it has no per-sample random
//! stream for augmentation. [`SampleLoader`] gives, for a seed and an epoch,
//! the same batches in the same order with the same random crops whatever
//! the number of workers: the order is a seeded shuffle, each sample's
//! transform draws from an rng seeded by (seed, epoch, index), and workers'
//! results are re-ordered before they are handed out.

use std::collections::BTreeMap;
use std::sync::mpsc::{channel, Receiver};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::rng::SeededRng;
use burn::tensor::Device;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::batch::{HostBatch, MultiViewBatch, MultiViewBatcher};
use crate::datasets::MultiViewDataset;
use crate::error::{DataError, Result};
use crate::sample::MultiViewSample;
use crate::transforms::Pipeline;

/// Settings of a [`SampleLoader`].
#[derive(Clone, Debug, PartialEq)]
pub struct LoaderConfig {
    /// Samples per batch.
    pub batch_size: usize,
    /// Loading threads; 0 loads on the caller's thread.
    pub workers: usize,
    /// Shuffle the order each epoch.
    pub shuffle: bool,
    /// Seed of the shuffles and of the transforms' randomness.
    pub seed: u64,
    /// Drop a last, smaller batch.
    pub drop_last: bool,
    /// Batches loaded ahead of the consumer (at least 1).
    pub prefetch: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self { batch_size: 1, workers: 0, shuffle: false, seed: 0, drop_last: false, prefetch: 4 }
    }
}

/// SplitMix64 finaliser: decorrelates (seed, epoch, index) into a seed.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The rng of sample `index` in `epoch`.
pub fn sample_rng(seed: u64, epoch: u64, index: usize) -> SeededRng {
    SeededRng::seed_from_u64(mix(mix(mix(seed) ^ epoch) ^ index as u64))
}

/// Loads transformed samples in batches.
pub struct SampleLoader<D> {
    dataset: Arc<D>,
    pipeline: Arc<Pipeline>,
    config: LoaderConfig,
}

impl<D: MultiViewDataset + 'static> SampleLoader<D> {
    /// A loader over `dataset`, applying `pipeline` to every sample.
    pub fn new(dataset: D, pipeline: Pipeline, config: LoaderConfig) -> Self {
        assert!(config.batch_size > 0, "batch_size must be at least 1");
        Self { dataset: Arc::new(dataset), pipeline: Arc::new(pipeline), config }
    }

    /// The dataset.
    pub fn dataset(&self) -> &D {
        &self.dataset
    }

    /// The settings.
    pub fn config(&self) -> &LoaderConfig {
        &self.config
    }

    /// The sample indices of an epoch, in delivery order.
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.dataset.len()).collect();
        if self.config.shuffle {
            order.shuffle(&mut SeededRng::seed_from_u64(mix(self.config.seed ^ mix(epoch))));
        }
        order
    }

    /// The batches (as index lists) of an epoch.
    pub fn batch_indices(&self, epoch: u64) -> Vec<Vec<usize>> {
        let bs = self.config.batch_size;
        let mut batches: Vec<Vec<usize>> = self.order(epoch).chunks(bs).map(<[usize]>::to_vec).collect();
        if self.config.drop_last && batches.last().is_some_and(|b| b.len() < bs) {
            batches.pop();
        }
        batches
    }

    /// Number of batches per epoch.
    pub fn num_batches(&self) -> usize {
        let (n, bs) = (self.dataset.len(), self.config.batch_size);
        if self.config.drop_last {
            n / bs
        } else {
            n.div_ceil(bs)
        }
    }

    /// The transformed samples of an epoch, batch by batch, in order.
    pub fn epoch_samples(&self, epoch: u64) -> EpochIter<Vec<MultiViewSample>> {
        let (dataset, pipeline, seed) = (self.dataset.clone(), self.pipeline.clone(), self.config.seed);
        let job = move |batch: &[usize]| -> Result<Vec<MultiViewSample>> { batch.iter().map(|&i| load_one(&*dataset, &pipeline, seed, epoch, i)).collect() };
        EpochIter::start(Arc::new(job), &self.config, self.batch_indices(epoch))
    }

    /// The host buffers of an epoch's batches, in order: loading, transforms
    /// and normalisation all run on the workers.
    pub fn epoch_host(&self, epoch: u64, batcher: &MultiViewBatcher) -> EpochIter<HostBatch> {
        self.epoch_host_from(epoch, 0, batcher)
    }

    /// [`Self::epoch_host`] from the epoch's batch `first` on, for a run
    /// resumed part way through an epoch: the same batches from there (each
    /// sample's transforms depend only on the seed, the epoch and its
    /// index), loaded by the workers.
    pub fn epoch_host_from(&self, epoch: u64, first: usize, batcher: &MultiViewBatcher) -> EpochIter<HostBatch> {
        let (dataset, pipeline, seed, batcher) = (self.dataset.clone(), self.pipeline.clone(), self.config.seed, batcher.clone());
        let job = move |batch: &[usize]| -> Result<HostBatch> {
            let samples: Vec<MultiViewSample> = batch.iter().map(|&i| load_one(&*dataset, &pipeline, seed, epoch, i)).collect::<Result<_>>()?;
            batcher.prepare(&samples)
        };
        let mut batches = self.batch_indices(epoch);
        let rest = batches.split_off(first.min(batches.len()));
        EpochIter::start(Arc::new(job), &self.config, rest)
    }

    /// The tensor batches of an epoch, in order. Workers prepare host
    /// buffers; tensors are made on the caller's thread, so a device is only
    /// ever used from one thread.
    pub fn epoch<'a>(&self, epoch: u64, batcher: &MultiViewBatcher, device: &'a Device) -> impl Iterator<Item = Result<MultiViewBatch>> + 'a {
        self.epoch_host(epoch, batcher).map(move |host| Ok(host?.to_tensors(device)))
    }
}

/// Loads one sample and transforms it with its own rng.
fn load_one(dataset: &dyn MultiViewDataset, pipeline: &Pipeline, seed: u64, epoch: u64, index: usize) -> Result<MultiViewSample> {
    pipeline.apply(dataset.sample(index)?, &mut sample_rng(seed, epoch, index))
}

/// Window bookkeeping shared by the workers and the consumer.
struct Progress {
    /// Next batch a worker will take.
    next: usize,
    /// Batches handed to the consumer.
    delivered: usize,
    /// The iterator was dropped.
    cancelled: bool,
}

/// The work of one batch (its sample indices) → its output.
type Job<T> = Arc<dyn Fn(&[usize]) -> Result<T> + Send + Sync>;

/// Iterator over one epoch's batches, in order.
pub struct EpochIter<T> {
    batches: Arc<Vec<Vec<usize>>>,
    job: Job<T>,
    /// Whether workers run the job (else the caller's thread does).
    threaded: bool,
    progress: Arc<(Mutex<Progress>, Condvar)>,
    receiver: Option<Receiver<(usize, Result<T>)>>,
    pending: BTreeMap<usize, Result<T>>,
    handles: Vec<JoinHandle<()>>,
    position: usize,
}

impl<T: Send + 'static> EpochIter<T> {
    fn start(job: Job<T>, config: &LoaderConfig, batches: Vec<Vec<usize>>) -> Self {
        let batches = Arc::new(batches);
        let progress = Arc::new((Mutex::new(Progress { next: 0, delivered: 0, cancelled: false }), Condvar::new()));
        let mut it = Self {
            batches: batches.clone(),
            job: job.clone(),
            threaded: config.workers > 0,
            progress: progress.clone(),
            receiver: None,
            pending: BTreeMap::new(),
            handles: Vec::new(),
            position: 0,
        };
        if config.workers == 0 {
            return it;
        }
        let window = config.prefetch.max(1) + config.workers;
        let (sender, receiver) = channel::<(usize, Result<T>)>();
        for w in 0..config.workers {
            let (job, batches, progress, sender) = (job.clone(), batches.clone(), progress.clone(), sender.clone());
            let handle = std::thread::Builder::new()
                .name(format!("ramdepth-loader-{w}"))
                .spawn(move || loop {
                    // Take the next batch once it is inside the window.
                    let b = {
                        let (lock, cv) = &*progress;
                        let mut p = lock.lock().expect("loader lock");
                        while !p.cancelled && p.next < batches.len() && p.next >= p.delivered + window {
                            p = cv.wait(p).expect("loader lock");
                        }
                        if p.cancelled || p.next >= batches.len() {
                            return;
                        }
                        p.next += 1;
                        p.next - 1
                    };
                    // A panicking dataset must not leave the consumer waiting forever.
                    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(&batches[b])))
                        .unwrap_or_else(|_| Err(DataError::Invalid(format!("loading batch {b} panicked"))));
                    if sender.send((b, out)).is_err() {
                        return;
                    }
                })
                .expect("spawning a loader thread");
            it.handles.push(handle);
        }
        it.receiver = Some(receiver);
        it
    }
}

impl<T> Iterator for EpochIter<T> {
    type Item = Result<T>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.position >= self.batches.len() {
            return None;
        }
        let b = self.position;
        self.position += 1;
        if !self.threaded {
            return Some((self.job)(&self.batches[b]));
        }
        let receiver = self.receiver.as_ref().expect("workers running");
        while !self.pending.contains_key(&b) {
            match receiver.recv() {
                Ok((i, out)) => {
                    self.pending.insert(i, out);
                }
                Err(_) => return Some(Err(DataError::Invalid("a loader thread died".into()))),
            }
        }
        let (lock, cv) = &*self.progress;
        lock.lock().expect("loader lock").delivered += 1;
        cv.notify_all();
        self.pending.remove(&b)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.batches.len() - self.position;
        (left, Some(left))
    }
}

impl<T> Drop for EpochIter<T> {
    fn drop(&mut self) {
        {
            let (lock, cv) = &*self.progress;
            if let Ok(mut p) = lock.lock() {
                p.cancelled = true;
            }
            cv.notify_all();
        }
        self.receiver = None;
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

/// Every sample of a dataset in index order, untransformed, on the caller's
/// thread (evaluation).
pub fn samples_in_order<D: MultiViewDataset + ?Sized>(dataset: &D) -> impl Iterator<Item = Result<MultiViewSample>> + '_ {
    (0..dataset.len()).map(move |i| dataset.sample(i))
}
