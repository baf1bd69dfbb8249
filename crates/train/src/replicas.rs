//! The gradients of one training step, on one device or data-parallel on
//! several.
//!
//! With several devices each takes an equal share of the batch and runs a
//! replica of the network (`Module::fork`, as burn-train's multi-device
//! strategy does), in a thread of its own, the threads taking turns to
//! queue their operations (`SyncMember::take_turn` says why). Their
//! BatchNorms normalise by the statistics of the whole batch
//! ([`ramdepth_runtime::batch_sync`]), and the loss is that of the whole
//! batch, Σ sums / Σ items over the shares: so the step computes the same
//! update as one device with the whole batch.
//! One backward through that loss gives each replica's parameters their
//! gradients; burn's `GradientsParams::to_device` brings them to the main
//! device and its `GradientsAccumulator` sums them there, where they are
//! clipped by their global norm and one optimiser step is taken.

use std::panic::{catch_unwind, AssertUnwindSafe};

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Tensor};
use ramdepth_model::{Ops, RamDepth, Upsampling, Views};
use ramdepth_runtime::batch_sync::{help_rayon_while_waiting, BatchSync, BreakOnPanic, SyncMember};

use crate::error::TrainError;
use crate::loss::SequenceLoss;
use crate::trainer::Batch;

/// The loss of a step and the gradients of the main model's parameters.
pub struct StepGradients {
    pub loss: Tensor<1>,
    pub grads: GradientsParams,
}

/// Forward, loss and backward of a batch on `devices` (autodiff devices,
/// the model's own first), given as one share per device, each on its
/// device ([`BatchSource::shares`](crate::trainer::BatchSource::shares)):
/// on one device the plain step; on several, each replica takes its share.
pub fn step_gradients(model: &RamDepth, shares: Vec<Batch>, devices: &[Device], iterations: usize, gamma: f32) -> Result<StepGradients, TrainError> {
    if shares.len() != devices.len() {
        return Err(TrainError::SharesMismatch { shares: shares.len(), devices: devices.len() });
    }
    if devices.len() <= 1 {
        let batch = shares.into_iter().next().expect("one share");
        let prediction = model.forward(&batch.views, iterations, Upsampling::EveryIteration);
        let loss = SequenceLoss::of(&prediction.depths, batch.gt, gamma).value();
        let grads = GradientsParams::from_grads(loss.backward(), model);
        return Ok(StepGradients { loss, grads });
    }
    let replicas: Vec<RamDepth> = devices[1..].iter().map(|d| model.clone().fork(d)).collect();
    let members = BatchSync::members(devices.len());
    let run = |replica: &RamDepth, share: Batch, member: &SyncMember| {
        let _break = BreakOnPanic(member);
        let _turn = member.take_turn();
        let ops = Ops::for_device(&share.views.reference.device()).with_sync(std::sync::Arc::new(member.clone()));
        let prediction = replica.forward_with(&share.views, iterations, Upsampling::EveryIteration, &ops);
        SequenceLoss::of(&prediction.depths, share.gt, gamma)
    };
    let mut shares = shares.into_iter();
    let main_share = shares.next().expect("a share per device");
    let parts: Vec<Result<SequenceLoss, String>> = std::thread::scope(|scope| {
        let others: Vec<_> =
            replicas.iter().zip(shares).zip(&members[1..]).map(|((replica, share), member)| scope.spawn(move || run(replica, share, member))).collect();
        // The main device's share on this thread: its BatchNorms keep the
        // running statistics, as on one device.
        let main = catch_unwind(AssertUnwindSafe(|| run(model, main_share, &members[0]))).map_err(panic_message);
        let others = others.into_iter().map(|h| {
            // This thread may be one of rayon's (see `help_rayon_while_waiting`).
            while !h.is_finished() {
                help_rayon_while_waiting();
            }
            h.join().map_err(panic_message)
        });
        std::iter::once(main).chain(others).collect()
    });
    let parts = parts.into_iter().enumerate().map(|(rank, p)| p.map_err(|message| TrainError::Replica { rank, message })).collect::<Result<Vec<_>, _>>()?;
    let main = &devices[0];
    let loss = SequenceLoss::combine(parts, main).value();
    let mut grads = loss.backward();
    let mut combined = GradientsAccumulator::new();
    combined.accumulate(model, GradientsParams::from_module(&mut grads, model));
    for replica in &replicas {
        combined.accumulate(model, GradientsParams::from_module(&mut grads, replica).to_device(main, model));
    }
    Ok(StepGradients { loss, grads: combined.grads() })
}

/// `batch`, made on the first device, cut along its items into one equal
/// share per device, each moved on to its device: for batch sources that
/// make tensors themselves (a loader's batches are cut on the host).
pub fn split(batch: Batch, devices: &[Device]) -> Result<Vec<Batch>, TrainError> {
    if devices.len() <= 1 {
        return Ok(vec![batch]);
    }
    let items = batch.gt.dims()[0];
    let n = devices.len();
    if !items.is_multiple_of(n) {
        return Err(TrainError::UnevenShares { items, devices: n });
    }
    let per = items / n;
    Ok(devices
        .iter()
        .enumerate()
        .map(|(k, device)| {
            let range = k * per..(k + 1) * per;
            let v = &batch.views;
            let views = Views {
                reference: v.reference.clone().slice_dim(0, range.clone()).to_device(device),
                sources: v.sources.clone().slice_dim(0, range.clone()).to_device(device),
                intrinsics: v.intrinsics.clone().slice_dim(0, range.clone()).to_device(device),
                poses: v.poses.clone().slice_dim(0, range.clone()).to_device(device),
                cameras: v.cameras.as_ref().map(|c| c.items(range.clone(), v.num_sources())),
            };
            Batch { views, gt: batch.gt.clone().slice_dim(0, range).to_device(device) }
        })
        .collect())
}

fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    match payload.downcast::<String>() {
        Ok(s) => *s,
        Err(payload) => payload.downcast::<&str>().map_or_else(|_| "a panic without a message".into(), |s| s.to_string()),
    }
}
