//! The ConvGRU's element-wise steps in training on flex (f32), each one
//! `Autodiff<Flex>` operation with one parallel pass forward and one
//! backward:
//!
//! - [`reset_concat`]: convq's input `[r·h ‖ x]`;
//! - [`blend`]: the new state h + z·(q − h).
//!
//! z and r are the two halves of the fused z‖r convolution's output.
//!
//! Why: burn composes them of two slices, a product, a concatenation, a
//! difference, a product and a sum, each a fresh map and a pass of its own,
//! and each with its backward steps; burn-flex runs maps of the step's size
//! (164 K values at 256×320) on one thread, and a slice's backward writes a
//! zero map the size of z‖r (BENCHMARKS.md, "Kernels and profiles").
//!
//! Gradients, with g the output's: for `[r·h ‖ x]`, ∂r = g_rh·h, ∂h = g_rh·r,
//! ∂x = g_x; for h + z(q − h), ∂z = g(q − h), ∂h = g(1 − z), ∂q = g·z.

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::flex::{contiguous, f32s, ELEMENTWISE_CHUNK};

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The shapes of one GRU step: batch, hidden channels, grid.
#[derive(Clone, Copy, Debug)]
struct Gates {
    b: usize,
    hidden: usize,
    height: usize,
    width: usize,
}

impl Gates {
    fn plane(&self) -> usize {
        self.height * self.width
    }

    /// Values of one image's hidden state.
    fn map(&self) -> usize {
        self.hidden * self.plane()
    }

    /// The shape of a map of `channels` channels on this grid.
    fn shape(&self, channels: usize) -> Vec<usize> {
        vec![self.b, channels, self.height, self.width]
    }

    /// Image n's z (`half` 0) or r (`half` 1) in z‖r.
    fn half<'a>(&self, zr: &'a [f32], n: usize, half: usize) -> &'a [f32] {
        &zr[(2 * n + half) * self.map()..][..self.map()]
    }
}

/// out[i] = f(a[i], b[i]), in parallel chunks.
fn map2(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) {
    out.par_chunks_mut(ELEMENTWISE_CHUNK)
        .zip(a.par_chunks(ELEMENTWISE_CHUNK))
        .zip(b.par_chunks(ELEMENTWISE_CHUNK))
        .for_each(|((o, a), b)| o.iter_mut().zip(a).zip(b).for_each(|((o, &a), &b)| *o = f(a, b)));
}

fn chunks(s: &[f32]) -> rayon::slice::Chunks<'_, f32> {
    s.par_chunks(ELEMENTWISE_CHUNK)
}

/// out[i] = f(a[i], b[i], c[i]), in parallel chunks.
fn map3(out: &mut [f32], a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32 + Sync) {
    out.par_chunks_mut(ELEMENTWISE_CHUNK)
        .zip(chunks(a))
        .zip(chunks(b))
        .zip(chunks(c))
        .for_each(|(((o, a), b), c)| o.iter_mut().zip(a).zip(b).zip(c).for_each(|(((o, &a), &b), &c)| *o = f(a, b, c)));
}

fn tensor(data: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape))
}

/// `[r·h ‖ x]` `[B, H + C, h, w]`, r the second half of `zr` `[B, 2H, h, w]`,
/// `h` `[B, H, h, w]`, `x` `[B, C, h, w]`. On flex with autodiff, in f32 (the caller's choice).
pub fn reset_concat(zr: Tensor<4>, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
    let [b, hidden, height, width] = h.dims();
    let c = x.dims()[1];
    assert_eq!(zr.dims(), [b, 2 * hidden, height, width], "z‖r of another shape than the hidden state");
    assert_eq!(x.dims(), [b, c, height, width], "GRU input of another grid than the hidden state");
    let g = Gates { b, hidden, height, width };
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (zr, h, x) = (primitive(zr), primitive(h), primitive(x));
    let prep = ResetBackward.prepare::<NoCheckpointing>([zr.node(), h.node(), x.node()]).compute_bound().stateful();
    let (zr, h, x) = (contiguous(zr.into_primitive()), contiguous(h.into_primitive()), contiguous(x.into_primitive()));
    let (map, input) = (g.map(), c * g.plane());
    let mut out = vec![0f32; b * (map + input)];
    for n in 0..b {
        let (rh, xo) = out[n * (map + input)..][..map + input].split_at_mut(map);
        map2(rh, g.half(f32s(&zr), n, 1), &f32s(&h)[n * map..][..map], |r, h| r * h);
        xo.copy_from_slice(&f32s(&x)[n * input..][..input]);
    }
    let out = tensor(out, g.shape(hidden + c));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(ResetSaved { zr, h, gates: g, channels: c }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Backend>(out)
}

#[derive(Debug)]
struct ResetBackward;

#[derive(Clone, Debug)]
struct ResetSaved {
    zr: FlexTensor,
    h: FlexTensor,
    gates: Gates,
    /// C, the channels of x.
    channels: usize,
}

impl Backward<Flex, 3> for ResetBackward {
    type State = ResetSaved;

    fn backward(self, ops: Ops<ResetSaved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_zr, node_h, node_x] = ops.parents;
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let ResetSaved { zr, h, gates: g, channels: c } = ops.state;
        let (zr, h, grad) = (f32s(&zr), f32s(&h), f32s(&grad));
        let (b, map, input) = (g.b, g.map(), c * g.plane());
        let g_rh = |n: usize| &grad[n * (map + input)..][..map];
        if let Some(node) = node_zr {
            // z gets nothing from here.
            let mut d = vec![0f32; 2 * b * map];
            for n in 0..b {
                map2(&mut d[(2 * n + 1) * map..][..map], g_rh(n), &h[n * map..][..map], |g, h| g * h);
            }
            grads.register::<Flex>(node.id, tensor(d, g.shape(2 * g.hidden)));
        }
        if let Some(node) = node_h {
            let mut d = vec![0f32; b * map];
            for n in 0..b {
                map2(&mut d[n * map..][..map], g_rh(n), g.half(zr, n, 1), |g, r| g * r);
            }
            grads.register::<Flex>(node.id, tensor(d, g.shape(g.hidden)));
        }
        if let Some(node) = node_x {
            let d: Vec<f32> = (0..b).flat_map(|n| grad[n * (map + input) + map..][..input].iter().copied()).collect();
            grads.register::<Flex>(node.id, tensor(d, g.shape(c)));
        }
    }
}

/// h + z·(q − h) `[B, H, h, w]`, z the first half of `zr` `[B, 2H, h, w]`.
/// On flex with autodiff, in f32 (the caller's choice).
pub fn blend(zr: Tensor<4>, h: Tensor<4>, q: Tensor<4>) -> Tensor<4> {
    let [b, hidden, height, width] = h.dims();
    assert_eq!(zr.dims(), [b, 2 * hidden, height, width], "z‖r of another shape than the hidden state");
    assert_eq!(q.dims(), h.dims(), "candidate state of another shape than the hidden state");
    let g = Gates { b, hidden, height, width };
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (zr, h, q) = (primitive(zr), primitive(h), primitive(q));
    let prep = BlendBackward.prepare::<NoCheckpointing>([zr.node(), h.node(), q.node()]).compute_bound().stateful();
    let (zr, h, q) = (contiguous(zr.into_primitive()), contiguous(h.into_primitive()), contiguous(q.into_primitive()));
    let map = g.map();
    let mut out = vec![0f32; b * map];
    let (hs, qs) = (f32s(&h), f32s(&q));
    for n in 0..b {
        map3(&mut out[n * map..][..map], g.half(f32s(&zr), n, 0), &hs[n * map..][..map], &qs[n * map..][..map], |z, h, q| h + z * (q - h));
    }
    let out = tensor(out, g.shape(hidden));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(BlendSaved { zr, h, q, gates: g }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Backend>(out)
}

#[derive(Debug)]
struct BlendBackward;

#[derive(Clone, Debug)]
struct BlendSaved {
    zr: FlexTensor,
    h: FlexTensor,
    q: FlexTensor,
    gates: Gates,
}

impl Backward<Flex, 3> for BlendBackward {
    type State = BlendSaved;

    fn backward(self, ops: Ops<BlendSaved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_zr, node_h, node_q] = ops.parents;
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let BlendSaved { zr, h, q, gates: g } = ops.state;
        let (zr, h, q, grad) = (f32s(&zr), f32s(&h), f32s(&q), f32s(&grad));
        let (b, map) = (g.b, g.map());
        fn image(t: &[f32], n: usize, map: usize) -> &[f32] {
            &t[n * map..][..map]
        }
        if let Some(node) = node_zr {
            // r gets nothing from here.
            let mut d = vec![0f32; 2 * b * map];
            for n in 0..b {
                map3(&mut d[2 * n * map..][..map], image(grad, n, map), image(h, n, map), image(q, n, map), |g, h, q| g * (q - h));
            }
            grads.register::<Flex>(node.id, tensor(d, g.shape(2 * g.hidden)));
        }
        if let Some(node) = node_h {
            let mut d = vec![0f32; b * map];
            for n in 0..b {
                map2(&mut d[n * map..][..map], image(grad, n, map), g.half(zr, n, 0), |g, z| g * (1.0 - z));
            }
            grads.register::<Flex>(node.id, tensor(d, g.shape(g.hidden)));
        }
        if let Some(node) = node_q {
            let mut d = vec![0f32; b * map];
            for n in 0..b {
                map2(&mut d[n * map..][..map], image(grad, n, map), g.half(zr, n, 0), |g, z| g * z);
            }
            grads.register::<Flex>(node.id, tensor(d, g.shape(g.hidden)));
        }
    }
}
