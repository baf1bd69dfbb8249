//! The correlation lookup for training on flex: an `Autodiff<Flex>`
//! operation with its own backward.
//!
//! Why: the gather version's backward is a chain of 20-odd element-wise
//! backward steps and four scatter-adds into volume-sized zero tensors,
//! several times its forward (BENCHMARKS.md, "Kernels and profiles"). Here
//! the backward is one parallel loop over the pixels, with the forward's
//! arithmetic ([`Window`], [`crate::lookup::Bilinear`]):
//! - the volume's gradient: each sample adds its output gradient times the
//!   corner weights to its four corners. A reference pixel's samples all
//!   lie in its own row of the volume, so pixels are independent tasks;
//! - the offsets' gradient: the output gradient times ∂value/∂x and
//!   ∂value/∂y of the bilinear sample, in the same pass; the coordinates'
//!   is its sum over the window.

use burn::tensor::{Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::flex::{contiguous, f32s};
use crate::lookup::{transpose_samples, Window};

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The model's correlation lookup, differentiable: `volume`
/// `[B·h·w, h·w]`, `coords` `[B, h, w, 2]`, `offsets` `[B, 2Z, h, w]`
/// (zeros where `None`) → `[B, Z, h, w]`, differentiable in all three.
/// On flex with autodiff, everything f32 (the caller's choice).
pub fn lookup_autodiff(volume: Tensor<2>, coords: Tensor<4>, offsets: Option<Tensor<4>>, [b, h, w]: [usize; 3], radius: usize) -> Tensor<4> {
    let z = (2 * radius + 1).pow(2);
    let device = coords.device();
    let offsets = offsets.unwrap_or_else(|| Tensor::zeros([b, 2 * z, h, w], &device));
    let volume = volume.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (the caller chose flex training)");
    let (coords, offsets) = (primitive(coords), primitive(offsets));
    let prep = LookupBackward.prepare::<NoCheckpointing>([volume.node(), coords.node(), offsets.node()]).compute_bound().stateful();
    let (volume, coords, offsets) = (contiguous(volume.into_primitive()), contiguous(coords.into_primitive()), contiguous(offsets.into_primitive()));
    let out = Window::new([b, h, w], radius, f32s(&coords), Some(f32s(&offsets))).read(f32s(&volume));
    let out = FlexTensor::from_data(TensorData::new(out, vec![b, z, h, w]));
    let out = match prep {
        OpsKind::Tracked(prep) => prep.finish(Saved { volume, coords, offsets, grid: [b, h, w], radius }, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Backend>(out)
}

#[derive(Debug)]
struct LookupBackward;

#[derive(Clone, Debug)]
struct Saved {
    volume: FlexTensor,
    coords: FlexTensor,
    offsets: FlexTensor,
    grid: [usize; 3],
    radius: usize,
}

impl Backward<Flex, 3> for LookupBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_volume, node_coords, node_offsets] = ops.parents;
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        let Saved { volume, coords, offsets, grid: [b, h, w], radius } = ops.state;
        let window = Window::new([b, h, w], radius, f32s(&coords), Some(f32s(&offsets)));
        let (g, volume) = (f32s(&g), f32s(&volume));
        let (z, hw) = (window.samples(), h * w);
        let tensor = |data: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(data, shape));
        // One task per reference pixel: its samples lie in its own row of the
        // volume (read for the position gradient, written for the volume's),
        // and its position gradients go to a pixel-major buffer `[B, h·w, Z, 2]`.
        let mut d_position = vec![0f32; b * hw * z * 2];
        let per_pixel = |row: usize, mut d_row: Option<&mut [f32]>, d_pos: &mut [f32]| {
            let (n, p) = (row / hw, row % hw);
            let plane = &volume[row * hw..][..hw];
            for zi in 0..z {
                let grad = g[(n * z + zi) * hw + p];
                let sample = window.sample(n, zi, p);
                if let Some(d_row) = d_row.as_deref_mut() {
                    let weights = sample.weights();
                    for (c, i) in sample.index.iter().enumerate() {
                        if let Some(i) = *i {
                            d_row[i] += weights[c] * grad;
                        }
                    }
                }
                let (gx, gy) = sample.gradient(plane);
                d_pos[2 * zi] = grad * gx;
                d_pos[2 * zi + 1] = grad * gy;
            }
        };
        let rows = d_position.par_chunks_exact_mut(2 * z).enumerate();
        if let Some(node) = node_volume {
            let mut d_volume = vec![0f32; b * hw * hw];
            rows.zip(d_volume.par_chunks_exact_mut(hw)).for_each(|((row, d_pos), d_row)| per_pixel(row, Some(d_row), d_pos));
            grads.register::<Flex>(node.id, tensor(d_volume, vec![b * hw, hw]));
        } else if node_coords.is_some() || node_offsets.is_some() {
            rows.for_each(|(row, d_pos)| per_pixel(row, None, d_pos));
        }
        if let Some(node) = node_coords {
            // x = coords + window + offset: the window's samples summed.
            let d_coords = d_position.chunks_exact(2 * z).flat_map(|d| [d.iter().step_by(2).sum::<f32>(), d.iter().skip(1).step_by(2).sum::<f32>()]).collect();
            grads.register::<Flex>(node.id, tensor(d_coords, vec![b, h, w, 2]));
        }
        if let Some(node) = node_offsets {
            // Plane 2z of `[B, 2Z, h, w]` is ∂/∂x of sample z, plane 2z + 1 ∂/∂y.
            let d_offsets = transpose_samples(&d_position, b, hw, 2 * z);
            grads.register::<Flex>(node.id, tensor(d_offsets, vec![b, 2 * z, h, w]));
        }
    }
}
