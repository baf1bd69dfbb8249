//! BatchNorm on batch statistics (training) as an `Autodiff<Flex>`
//! operation with its own backward.
//!
//! Why: burn composes `batch_norm_train` and its backward of generic tensor
//! operations, each a pass over the whole activation with a fresh output,
//! a large share of the paper config's training step (BENCHMARKS.md,
//! "Kernels and profiles"). Here the forward is two passes per channel (mean, then
//! variance, accumulated in f64) and one for the output, and the backward one
//! for the two per-channel sums and one for the input gradient:
//! - y = γ·x̂ + β with x̂ = (x − μ)/√(σ² + ε), σ² the biased batch variance;
//! - dβ = Σ dy, dγ = Σ dy·x̂ (sums over batch and pixels);
//! - dx = γ/√(σ² + ε) · (dy − dβ/N − x̂·dγ/N).
//!
//! It keeps the input for the backward, as burn's does.

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::flex::{contiguous, f32s};

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The normalised output (differentiable in `x`, `gamma` and `beta`), and
/// the batch mean and biased variance (`[C]`, not tracked). On flex with
/// autodiff, in f32 (the caller's choice).
pub fn batch_norm_train(x: Tensor<4>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f64) -> (Tensor<4>, Tensor<1>, Tensor<1>) {
    let device = x.device();
    let [b, c, h, w] = x.dims();
    let x = x.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let gamma = gamma.try_into_primitive::<Backend>().expect("an autodiff flex tensor");
    let beta = beta.try_into_primitive::<Backend>().expect("an autodiff flex tensor");
    let prep = BatchNormBackward.prepare::<NoCheckpointing>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful();
    let (x, gamma, beta) = (contiguous(x.into_primitive()), contiguous(gamma.into_primitive()), contiguous(beta.into_primitive()));
    let (xs, g, bt) = (f32s(&x), f32s(&gamma), f32s(&beta));
    let plane = h * w;
    let n = (b * plane) as f64;
    // Per channel: the mean, then the variance around it (two passes keep
    // the variance accurate where the mean is large).
    let planes = |ch: usize| (0..b).map(move |i| &xs[(i * c + ch) * plane..][..plane]);
    let stats: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let mean = planes(ch).map(|p| p.iter().map(|&v| v as f64).sum::<f64>()).sum::<f64>() / n;
            let var = planes(ch).map(|p| p.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>()).sum::<f64>() / n;
            (mean, var)
        })
        .collect();
    let inv_std: Vec<f32> = stats.iter().map(|&(_, var)| (1.0 / (var + epsilon).sqrt()) as f32).collect();
    let mean: Vec<f32> = stats.iter().map(|&(m, _)| m as f32).collect();
    let mut y = vec![0f32; xs.len()];
    y.par_chunks_exact_mut(plane).zip(xs.par_chunks_exact(plane)).enumerate().for_each(|(k, (y, x))| {
        let ch = k % c;
        // y = a·x + d, with a = γ/σ̂ and d = β − a·μ; centred, a·(x − μ) + β,
        // where a·μ dwarfs β (σ̂ tiny, e.g. one value per channel), as the
        // rounding of a·x would then show in y. Only there: the centred
        // form made the whole training step slower.
        let (a, m, beta) = (g[ch] * inv_std[ch], mean[ch], bt[ch]);
        if (a * m).abs() > 10.0 * beta.abs().max(1.0) {
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = a * (x - m) + beta);
        } else {
            let d = beta - a * m;
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = a * x + d);
        }
    });
    let out = FlexTensor::from_data(TensorData::new(y, [b, c, h, w]));
    let variance: Vec<f32> = stats.iter().map(|&(_, v)| v as f32).collect();
    let (mean_t, var_t) = (Tensor::from_data(TensorData::new(mean.clone(), [c]), &device), Tensor::from_data(TensorData::new(variance, [c]), &device));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(Saved { x, gamma, mean, inv_std }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    (Tensor::from_primitive::<Backend>(out), mean_t, var_t)
}

#[derive(Debug)]
struct BatchNormBackward;

#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    gamma: FlexTensor,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
}

impl Backward<Flex, 3> for BatchNormBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let dy = contiguous(grads.consume::<Flex>(&ops.node));
        let Saved { x, gamma, mean, inv_std } = ops.state;
        let [b, c, h, w] = x.layout().shape().dims::<4>();
        let plane = h * w;
        let n = (b * plane) as f64;
        let (xs, dys, g) = (f32s(&x), f32s(&dy), f32s(&gamma));
        // Per channel: Σ dy (dβ) and Σ dy·x̂ (dγ).
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (m, s) = (mean[ch], inv_std[ch]);
                (0..b).fold((0.0, 0.0), |(sd, sdx), i| {
                    let at = (i * c + ch) * plane;
                    let (x, dy) = (&xs[at..][..plane], &dys[at..][..plane]);
                    let (a, bb) = x.iter().zip(dy).fold((0.0f64, 0.0f64), |(a, bb), (&x, &dy)| (a + dy as f64, bb + (dy * (x - m) * s) as f64));
                    (sd + a, sdx + bb)
                })
            })
            .collect();
        let tensor = |data: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(data, shape));
        if let Some(node) = node_x {
            let mut dx = vec![0f32; xs.len()];
            dx.par_chunks_exact_mut(plane).enumerate().for_each(|(k, dx)| {
                let ch = k % c;
                let (m, s) = (mean[ch], inv_std[ch]);
                let (mean_dy, mean_dy_xhat) = ((sums[ch].0 / n) as f32, (sums[ch].1 / n) as f32);
                let scale = g[ch] * s;
                let (x, dy) = (&xs[k * plane..][..plane], &dys[k * plane..][..plane]);
                for ((dx, &x), &dy) in dx.iter_mut().zip(x).zip(dy) {
                    *dx = scale * (dy - mean_dy - (x - m) * s * mean_dy_xhat);
                }
            });
            grads.register::<Flex>(node.id, tensor(dx, vec![b, c, h, w]));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, tensor(sums.iter().map(|s| s.1 as f32).collect(), vec![c]));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, tensor(sums.iter().map(|s| s.0 as f32).collect(), vec![c]));
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::module::batch_norm_train as burn_batch_norm_train;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::test_util::relative_l2 as rel;

    /// Output, statistics and the three gradients against burn's
    /// `batch_norm_train`: output and statistics within 1e-4 of max(1, |v|)
    /// per element, gradients within 1e-5 relative L2. The input has a large
    /// mean (3) to exercise the variance's accuracy.
    #[test]
    fn matches_burn_with_gradients() {
        let device = Device::flex().autodiff();
        for [b, c, h, w] in [[2, 8, 6, 7], [5, 16, 12, 10], [1, 3, 1, 1], [1, 4, 9, 1]] {
            let x = Tensor::<4>::random([b, c, h, w], Distribution::Normal(3.0, 2.0), &device).require_grad();
            let gamma = Tensor::<1>::random([c], Distribution::Normal(1.0, 0.5), &device).require_grad();
            let beta = Tensor::<1>::random([c], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let g = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &device);
            let (ours, mean, var) = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
            let grads_ours = (ours.clone() * g.clone()).sum().backward();
            let reference = burn_batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
            let grads_ref = (reference.output.clone() * g).sum().backward();
            let what = format!("[{b}, {c}, {h}, {w}]");
            let scaled = |a: Tensor<4>, r: Tensor<4>| ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>();
            assert!(scaled(ours, reference.output) < 1e-4, "{what}: output");
            let flat = |t: Tensor<1>| t.reshape([1, 1, 1, c]);
            assert!(scaled(flat(mean), flat(reference.mean)) < 1e-4, "{what}: mean");
            assert!(scaled(flat(var), flat(reference.variance)) < 1e-4, "{what}: variance");
            let dx = rel(x.grad(&grads_ours).unwrap(), x.grad(&grads_ref).unwrap());
            let dg = rel(gamma.grad(&grads_ours).unwrap(), gamma.grad(&grads_ref).unwrap());
            let db = rel(beta.grad(&grads_ours).unwrap(), beta.grad(&grads_ref).unwrap());
            // One value per channel ([1, 3, 1, 1]) normalises to 0 with no
            // gradient into x at all: compare absolutely there.
            let dx_ok = if b * h * w == 1 { x.grad(&grads_ours).unwrap().abs().max().into_scalar::<f32>() < 1e-5 } else { dx < 1e-5 };
            assert!(dx_ok && dg < 1e-5 && db < 1e-5, "{what}: gradient errors x {dx}, gamma {dg}, beta {db}");
        }
    }
}
