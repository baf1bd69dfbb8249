//! The convex combination of the upsampler (the model's iteration step 6: a
//! softmax over the 3×3 neighbourhood per sub-pixel, then the weighted sum
//! of the neighbours' depths) as one loop on flex in f32: a plain loop in
//! inference, an `Autodiff<Flex>` operation with its own backward in
//! training.
//!
//! Why: burn composes it of a softmax (max, subtract, exp, sum, divide),
//! nine shifted slices, a broadcast product and a sum, each a pass over the
//! 576-channel mask into a fresh map, and as many backward steps, each
//! keeping its intermediates. A training step upsamples every iteration,
//! so this loop takes about half the time and lowers the step's peak
//! memory (BENCHMARKS.md, "Kernels and profiles").
//!
//! With p_k the softmax weights and N_k the neighbours' depths of one
//! output pixel, out = Σ_k p_k N_k; given its gradient g,
//! ∂/∂logit_k = p_k (N_k − out) g and each neighbour's depth gets p_k g.

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::flex::{contiguous, f32s, read_flex};

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The upsampling factor: one low-resolution pixel is SCALE×SCALE full ones.
pub const SCALE: usize = 8;

/// Neighbours of the 3×3 window.
const K: usize = 9;
/// Sub-pixels per low-resolution pixel.
const SUB: usize = SCALE * SCALE;

/// `mask` `[B, 9·64, h, w]` (channel k·64 + 8a + c: neighbour k, sub-pixel
/// row a and column c), its logits `scale · mask`, and `depth` `[B, 1, h, w]`
/// → the full-resolution depth `[B, 1, 8h, 8w]`. f32 on flex, for inference.
pub fn convex_combination(mask: Tensor<4>, depth: Tensor<4>, scale: f32) -> Tensor<4> {
    let [b, _, h, w] = depth.dims();
    assert_eq!(mask.dims(), [b, K * SUB, h, w], "a convex-upsampling mask for another grid");
    let device = mask.device();
    let (mask, depth) = (read_flex(mask), read_flex(depth));
    let out = Combination { mask: f32s(&mask), depth: f32s(&depth), scale, b, h, w }.forward();
    Tensor::from_data(TensorData::new(out, [b, 1, SCALE * h, SCALE * w]), &device)
}

/// [`convex_combination`] for training: f32 on flex with autodiff,
/// differentiable in the mask and the depth.
pub fn convex_combination_autodiff(mask: Tensor<4>, depth: Tensor<4>, scale: f32) -> Tensor<4> {
    let [b, _, h, w] = depth.dims();
    assert_eq!(mask.dims(), [b, K * SUB, h, w], "a convex-upsampling mask for another grid");
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (mask, depth) = (primitive(mask), primitive(depth));
    let prep = ConvexBackward.prepare::<NoCheckpointing>([mask.node(), depth.node()]).compute_bound().stateful();
    let (mask, depth) = (contiguous(mask.into_primitive()), contiguous(depth.into_primitive()));
    let out = Combination { mask: f32s(&mask), depth: f32s(&depth), scale, b, h, w }.forward();
    let out = FlexTensor::from_data(TensorData::new(out, vec![b, 1, SCALE * h, SCALE * w]));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(Saved { mask, depth, scale }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Backend>(out)
}

struct Combination<'a> {
    mask: &'a [f32],
    depth: &'a [f32],
    scale: f32,
    b: usize,
    h: usize,
    w: usize,
}

impl Combination<'_> {
    /// (pixel, its neighbour k) as flat indices into an `h`×`w` plane, for
    /// the pixels whose neighbour k lies inside it: (y + k/3 − 1, x + k%3 − 1).
    fn neighbour_pairs(&self, k: usize) -> impl Iterator<Item = (usize, usize)> {
        let (h, w) = (self.h, self.w);
        let (dy, dx) = (k / 3, k % 3);
        (0..h)
            .filter(move |y| (1..=h).contains(&(y + dy)))
            .flat_map(move |y| (0..w).filter(move |x| (1..=w).contains(&(x + dx))).map(move |x| (y * w + x, (y + dy - 1) * w + x + dx - 1)))
    }

    /// The depths of neighbour k of every pixel of image n, `[9, h·w]`,
    /// zero outside the grid.
    fn neighbours(&self, n: usize) -> Vec<f32> {
        let hw = self.h * self.w;
        let mut out = vec![0f32; K * hw];
        for k in 0..K {
            for (i, j) in self.neighbour_pairs(k) {
                out[k * hw + i] = self.depth[n * hw + j];
            }
        }
        out
    }

    /// Task t = (image, sub-pixel): the softmax weights `[9, h·w]` and the
    /// output plane `[h·w]` of that sub-pixel, `neighbours` being its
    /// image's.
    fn sub_pixel(&self, t: usize, neighbours: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (n, s) = (t / SUB, t % SUB);
        let hw = self.h * self.w;
        let plane = |k: usize| &self.mask[(n * K * SUB + k * SUB + s) * hw..][..hw];
        // Plane by plane, so that the passes over h·w vectorise.
        let mut max = vec![f32::NEG_INFINITY; hw];
        for k in 0..K {
            max.iter_mut().zip(plane(k)).for_each(|(m, &l)| *m = m.max(self.scale * l));
        }
        let mut p = vec![0f32; K * hw];
        let (mut sum, mut out) = (vec![0f32; hw], vec![0f32; hw]);
        for k in 0..K {
            let (pk, nk) = (&mut p[k * hw..][..hw], &neighbours[k * hw..][..hw]);
            for i in 0..hw {
                let e = (self.scale * plane(k)[i] - max[i]).exp();
                pk[i] = e;
                sum[i] += e;
                out[i] += e * nk[i];
            }
        }
        let inv: Vec<f32> = sum.iter().map(|s| 1.0 / s).collect();
        out.iter_mut().zip(&inv).for_each(|(o, i)| *o *= i);
        for k in 0..K {
            p[k * hw..][..hw].iter_mut().zip(&inv).for_each(|(p, i)| *p *= i);
        }
        (p, out)
    }

    /// `[B, 1, 8h, 8w]`.
    fn forward(&self) -> Vec<f32> {
        let (h, w) = (self.h, self.w);
        let neighbours: Vec<Vec<f32>> = (0..self.b).map(|n| self.neighbours(n)).collect();
        let planes: Vec<Vec<f32>> = (0..self.b * SUB).into_par_iter().map(|t| self.sub_pixel(t, &neighbours[t / SUB]).1).collect();
        let mut out = vec![0f32; self.b * SUB * h * w];
        // Output row 8y + a of image n: sub-pixels (a, 0..8) of row y interleaved.
        out.par_chunks_exact_mut(SCALE * w).enumerate().for_each(|(row, dst)| {
            let (n, r) = (row / (SCALE * h), row % (SCALE * h));
            let (y, a) = (r / SCALE, r % SCALE);
            for (c, plane) in planes[n * SUB + a * SCALE..][..SCALE].iter().enumerate() {
                for x in 0..w {
                    dst[x * SCALE + c] = plane[y * w + x];
                }
            }
        });
        out
    }

    /// (∂L/∂mask `[B, 9·64, h, w]`, ∂L/∂depth `[B, 1, h, w]`) from ∂L/∂out.
    fn backward(&self, g: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (b, h, w) = (self.b, self.h, self.w);
        let hw = h * w;
        let neighbours: Vec<Vec<f32>> = (0..b).map(|n| self.neighbours(n)).collect();
        // Per task: ∂/∂logit `[9, h·w]` and p_k g per neighbour `[9, h·w]`.
        let parts: Vec<(Vec<f32>, Vec<f32>)> = (0..b * SUB)
            .into_par_iter()
            .map(|t| {
                let (n, s) = (t / SUB, t % SUB);
                let (a, c) = (s / SCALE, s % SCALE);
                let (mut p, out) = self.sub_pixel(t, &neighbours[n]);
                // This sub-pixel's output gradient, `[h·w]`.
                let gs: Vec<f32> = (0..hw).map(|i| g[(n * SCALE * h + SCALE * (i / w) + a) * SCALE * w + SCALE * (i % w) + c]).collect();
                let mut d_logit = vec![0f32; K * hw];
                for k in 0..K {
                    let (pk, nk, dk) = (&mut p[k * hw..][..hw], &neighbours[n][k * hw..][..hw], &mut d_logit[k * hw..][..hw]);
                    for i in 0..hw {
                        dk[i] = self.scale * pk[i] * (nk[i] - out[i]) * gs[i];
                        pk[i] *= gs[i];
                    }
                }
                (d_logit, p)
            })
            .collect();
        let mut d_mask = vec![0f32; b * K * SUB * hw];
        d_mask.par_chunks_exact_mut(hw).enumerate().for_each(|(plane, dst)| {
            let (n, channel) = (plane / (K * SUB), plane % (K * SUB));
            let (k, s) = (channel / SUB, channel % SUB);
            dst.copy_from_slice(&parts[n * SUB + s].0[k * hw..][..hw]);
        });
        // Each pixel's weight of neighbour k goes to that neighbour.
        let mut d_depth = vec![0f32; b * hw];
        d_depth.par_chunks_exact_mut(hw).enumerate().for_each(|(n, dst)| {
            for part in &parts[n * SUB..][..SUB] {
                for k in 0..K {
                    for (i, j) in self.neighbour_pairs(k) {
                        dst[j] += part.1[k * hw + i];
                    }
                }
            }
        });
        (d_mask, d_depth)
    }
}

#[derive(Debug)]
struct ConvexBackward;

#[derive(Clone, Debug)]
struct Saved {
    mask: FlexTensor,
    depth: FlexTensor,
    scale: f32,
}

impl Backward<Flex, 2> for ConvexBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_mask, node_depth] = ops.parents;
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        let Saved { mask, depth, scale } = ops.state;
        let [b, _, h, w] = depth.layout().shape().dims::<4>();
        let combination = Combination { mask: f32s(&mask), depth: f32s(&depth), scale, b, h, w };
        let (d_mask, d_depth) = combination.backward(f32s(&g));
        let tensor = |data: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(data, shape));
        if let Some(node) = node_mask {
            grads.register::<Flex>(node.id, tensor(d_mask, vec![b, K * SUB, h, w]));
        }
        if let Some(node) = node_depth {
            grads.register::<Flex>(node.id, tensor(d_depth, vec![b, 1, h, w]));
        }
    }
}
