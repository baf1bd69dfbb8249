//! BatchNorm statistics over the shares of several replicas.
//!
//! Data-parallel training runs one replica of the network per device, each
//! on its share of the batch. BatchNorm in training normalises by the
//! batch's statistics, so replicas that each used their own share's would
//! compute another function than one device with the whole batch (with a
//! share of one sample, an instance norm). A [`BatchSync`] joins the
//! replicas' BatchNorms: each layer's per-channel sums are gathered from
//! every replica, so every share is normalised by the statistics of the
//! whole batch (what PyTorch calls SyncBatchNorm). The gathered sums are
//! tensors of the autodiff graph, moved between devices by `to_device`, so
//! one backward through the replicas' summed losses gives every replica the
//! gradients of the whole batch's loss.
//!
//! The replicas run one thread each and meet at every BatchNorm layer,
//! taking turns to queue their operations ([`SyncMember::take_turn`] says
//! why); a replica that fails breaks the sync, and every replica waiting in
//! it panics with that reason instead of waiting for ever.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use burn::tensor::{Device, Tensor};
use ramdepth_model::ops::{BatchStatistics, StatisticsSync};

/// The meeting point of `members` replicas, shared by their [`SyncMember`]s.
#[derive(Debug)]
pub struct BatchSync {
    members: usize,
    state: Mutex<Round>,
    /// Signalled whenever `state` changes.
    changed: Condvar,
}

#[derive(Debug, Default)]
struct Round {
    /// Rounds completed so far.
    generation: u64,
    slots: Vec<Option<Tensor<1>>>,
    filled: usize,
    /// Every contribution of the last completed round, by rank.
    gathered: Option<Arc<Vec<Tensor<1>>>>,
    /// The member whose operations run now ([`SyncMember::take_turn`]).
    turn: Option<usize>,
    broken: Option<String>,
}

/// A member's turn to run; it ends when dropped.
pub struct Turn<'a>(&'a SyncMember);

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        self.0.end_turn();
    }
}

/// One replica's handle on a [`BatchSync`]: its rank (0 is the replica
/// on the main device, the one that keeps the running statistics).
#[derive(Clone, Debug)]
pub struct SyncMember {
    sync: Arc<BatchSync>,
    rank: usize,
}

impl PartialEq for SyncMember {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.sync, &other.sync) && self.rank == other.rank
    }
}

impl Eq for SyncMember {}

impl BatchSync {
    /// A sync of `members` replicas and the handle of each, by rank.
    pub fn members(members: usize) -> Vec<SyncMember> {
        let sync = Arc::new(BatchSync { members, state: Mutex::new(Round { slots: vec![None; members], ..Round::default() }), changed: Condvar::new() });
        (0..members).map(|rank| SyncMember { sync: sync.clone(), rank }).collect()
    }

    fn lock(&self) -> MutexGuard<'_, Round> {
        // A replica that panicked while holding the lock broke the sync
        // already; the state is still consistent enough to report that.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

impl SyncMember {
    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn members(&self) -> usize {
        self.sync.members
    }

    /// Waits (helping rayon where this is one of its threads) until `done`
    /// holds of the state or the sync is broken, then panics if broken.
    fn wait_until<'a>(&'a self, mut round: MutexGuard<'a, Round>, done: impl Fn(&Round) -> bool) -> MutexGuard<'a, Round> {
        let sync = &self.sync;
        while !done(&round) && round.broken.is_none() {
            if rayon::current_thread_index().is_some() {
                drop(round);
                help_rayon_while_waiting();
                round = sync.lock();
            } else {
                round = sync.changed.wait(round).unwrap_or_else(|poisoned| poisoned.into_inner());
            }
        }
        if let Some(why) = &round.broken {
            panic!("the replicas' BatchNorm sync is broken: {why}");
        }
        round
    }

    /// Takes the turn to run: the replicas' operations run one replica at a
    /// time, handing the turn on at each BatchNorm ([`Self::gather`]).
    ///
    /// Why: the replicas' autodiff graphs join at every BatchNorm, and
    /// burn-autodiff 0.22.1 can lose a node that one thread registers while
    /// another merges its graph ("graph tape has already been consumed" at
    /// the backward). On a GPU the operations are only queued on the turn,
    /// so the devices still compute at the same time; on a CPU the replicas
    /// share its cores anyway. The turn ends when the returned value drops.
    pub fn take_turn(&self) -> Turn<'_> {
        let mut round = self.wait_until(self.sync.lock(), |r| r.turn.is_none());
        round.turn = Some(self.rank);
        Turn(self)
    }

    fn end_turn(&self) {
        let mut round = self.sync.lock();
        if round.turn == Some(self.rank) {
            round.turn = None;
            self.sync.changed.notify_all();
        }
    }

    /// Every member's `value`, by rank, once all have given theirs. A
    /// member holding the turn hands it on while it waits, and takes it
    /// back after.
    fn gather(&self, value: Tensor<1>) -> Vec<Tensor<1>> {
        let sync = &self.sync;
        let mut round = self.wait_until(sync.lock(), |_| true);
        let held = round.turn == Some(self.rank);
        if held {
            round.turn = None;
        }
        let generation = round.generation;
        round.slots[self.rank] = Some(value);
        round.filled += 1;
        if round.filled == sync.members {
            let values: Vec<Tensor<1>> = round.slots.iter_mut().map(|s| s.take().expect("every slot filled")).collect();
            round.gathered = Some(Arc::new(values));
            round.filled = 0;
            round.generation += 1;
        }
        sync.changed.notify_all();
        // A member cannot complete the next round before this one has
        // contributed to it, so `gathered` still holds this round's values.
        let mut round = self.wait_until(round, |r| r.generation != generation);
        let gathered = round.gathered.as_ref().expect("a completed round").to_vec();
        if held {
            round = self.wait_until(round, |r| r.turn.is_none());
            round.turn = Some(self.rank);
        }
        drop(round);
        gathered
    }

    /// Σ over every member of `value`, on `device` (autodiff-tracked).
    pub fn all_sum(&self, value: Tensor<1>, device: &Device) -> Tensor<1> {
        let gathered = self.gather(value);
        let mut sum: Option<Tensor<1>> = None;
        for v in gathered {
            let v = v.to_device(device);
            sum = Some(match sum {
                Some(s) => s + v,
                None => v,
            });
        }
        sum.expect("at least one member")
    }

    /// Marks the sync broken (a replica failed): members waiting in it, and
    /// any that reach it later, panic with `why`.
    pub fn break_with(&self, why: impl Into<String>) {
        let mut round = self.sync.lock();
        round.broken.get_or_insert(why.into());
        self.sync.changed.notify_all();
    }

    /// Per-channel batch statistics of `x` (`[B, C, H, W]`) over every
    /// member's share: the mean and the biased variance, the variance in
    /// two passes around the gathered mean, and the unbiased variance
    /// (detached) that running statistics fold in. The sample count stays
    /// a tensor: reading it back would stall a GPU at every layer.
    pub fn batch_statistics(&self, x: &Tensor<4>) -> BatchStatistics {
        let [b, c, h, w] = x.dims();
        let device = x.device();
        // The count travels with the sums: shares need not be equal.
        let count = Tensor::<1>::from_floats([(b * h * w) as f32], &device);
        let sums = Tensor::cat(vec![x.clone().sum_dim(0).sum_dim(2).sum_dim(3).reshape([c]), count], 0);
        let total = self.all_sum(sums, &device);
        let n = total.clone().slice(c..c + 1).detach();
        let mean = total.slice(0..c).div(n.clone());
        let centred = x.clone() - mean.clone().reshape([1, c, 1, 1]);
        let squares = centred.square().sum_dim(0).sum_dim(2).sum_dim(3).reshape([c]);
        let var = self.all_sum(squares, &device).div(n.clone());
        let unbiased = var.clone().detach().mul(n.clone().div(n.sub_scalar(1.0).clamp_min(1.0)));
        BatchStatistics { mean, var, unbiased }
    }
}

/// The replicas' sync as the model's operations see it
/// ([`ramdepth_model::ops::Ops::with_sync`]).
impl StatisticsSync for SyncMember {
    fn batch_statistics(&self, x: &Tensor<4>) -> BatchStatistics {
        SyncMember::batch_statistics(self, x)
    }

    fn rank(&self) -> usize {
        self.rank
    }
}

/// One turn of waiting on a thread of rayon's global pool: runs a job of
/// the pool if one is queued, else sleeps briefly. A pool thread must not
/// block outright while other replicas wait on the pool: the `ramdepth`
/// binary's main thread is one of the pool's threads
/// ([`crate::device::join_cpu_pool`]), and with one thread it is the only
/// one that could run their operations.
pub fn help_rayon_while_waiting() {
    if !matches!(rayon::yield_now(), Some(rayon::Yield::Executed)) {
        std::thread::sleep(std::time::Duration::from_micros(50));
    }
}

/// Breaks `member`'s sync if dropped while panicking: put in each replica's
/// thread, so that a replica that fails never leaves the others waiting.
pub struct BreakOnPanic<'a>(pub &'a SyncMember);

impl Drop for BreakOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.break_with(format!("replica {} failed", self.0.rank));
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// Two members on two threads: each share's statistics are those of
    /// the concatenated batch, and so are the gradients of a loss over both.
    #[test]
    fn two_shares_see_the_statistics_of_the_whole_batch() {
        let device = Device::flex().autodiff();
        let whole = Tensor::<4>::random([3, 4, 5, 6], Distribution::Normal(2.0, 3.0), &device).require_grad();
        let share = |r: std::ops::Range<usize>| whole.clone().slice_dim(0, r);
        let (a, b) = (share(0..1), share(1..3));
        let members = BatchSync::members(2);
        let stats = std::thread::scope(|s| {
            let m1 = members[1].clone();
            let other = s.spawn(move || {
                let _guard = BreakOnPanic(&m1);
                let _turn = m1.take_turn();
                m1.batch_statistics(&b)
            });
            let mine = {
                let _turn = members[0].take_turn();
                members[0].batch_statistics(&a)
            };
            (mine, other.join().expect("replica 1"))
        });
        let (s0, s1) = stats;
        let (mean0, var0, mean1, var1) = (s0.mean, s0.var, s1.mean, s1.var);
        let host = |t: Tensor<1>| t.try_to_vec_as::<f32>().unwrap();
        let flat = whole.clone().swap_dims(0, 1).reshape([4, 90]);
        let mean = flat.clone().mean_dim(1).reshape([4]);
        let var = (flat - mean.clone().reshape([4, 1])).square().mean_dim(1).reshape([4]);
        for (got, want) in [
            (host(mean0.clone()), host(mean.clone())),
            (host(mean1.clone()), host(mean.clone())),
            (host(var0.clone()), host(var.clone())),
            (host(var1.clone()), host(var.clone())),
        ] {
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{got:?} vs {want:?}");
            }
        }
        // The unbiased variance uses the whole batch's count, 90.
        for (u, v) in host(s1.unbiased).iter().zip(host(var.clone())) {
            assert!((u - v * 90.0 / 89.0).abs() <= 1e-5 * v.max(1.0), "unbiased {u} vs {v}·90/89");
        }
        // Gradients through both members' statistics reach the whole batch.
        let g_sync = (mean0.sum() + var1.sum()).backward();
        let g_sync = whole.grad(&g_sync).unwrap().try_to_vec_as::<f32>().unwrap();
        let g_ref = (mean.sum() + var.sum()).backward();
        let g_ref = whole.grad(&g_ref).unwrap().try_to_vec_as::<f32>().unwrap();
        for (g, w) in g_sync.iter().zip(&g_ref) {
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "gradient {g} vs {w}");
        }
    }

    #[test]
    fn a_failed_member_breaks_the_sync_instead_of_hanging() {
        let device = Device::flex();
        let members = BatchSync::members(2);
        let waited = std::thread::scope(|s| {
            let m0 = members[0].clone();
            let waiting = s.spawn(move || m0.all_sum(Tensor::<1>::ones([2], &device), &device));
            let m1 = members[1].clone();
            let failing = s.spawn(move || {
                let _guard = BreakOnPanic(&m1);
                panic!("its data could not be read");
            });
            assert!(failing.join().is_err());
            waiting.join()
        });
        let message = waited.expect_err("the waiting member must not return").downcast::<String>().expect("a message");
        assert!(message.contains("replica 1 failed"), "{message}");
    }
}
