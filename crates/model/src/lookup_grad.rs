//! The correlation lookup for training on flex: an `Autodiff<Flex>`
//! operation with its own backward.
//!
//! Why: the gather version's backward is a chain of 20-odd element-wise
//! backward steps and four scatter-adds into volume-sized zero tensors;
//! at the 1/8 grid of 256×320 it took about 45 ms per iteration against
//! 18 ms for its forward (BENCHMARKS.md, "Seventh session"). Here the
//! backward is one parallel loop over the pixels, with the forward's
//! arithmetic ([`Window`], [`crate::correlation::Bilinear`]):
//! - the volume's gradient: each sample adds its output gradient times the
//!   corner weights to its four corners. A reference pixel's samples all
//!   lie in its own row of the volume, so pixels are independent tasks;
//! - the offsets' gradient: the output gradient times ∂value/∂x and
//!   ∂value/∂y of the bilinear sample, in the same pass; the coordinates'
//!   is its sum over the window.

use burn::tensor::{DType, Device, Tensor, TensorData};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::Autodiff;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::correlation::{transpose_samples, Window};
use crate::shifted_conv::{contiguous, f32s};

/// Whether [`lookup_autodiff`] applies: everything f32 on flex with autodiff
/// (without gradient checkpointing).
pub fn applies(volume: &Tensor<2>, coords: &Tensor<4>, offsets: Option<&Tensor<4>>) -> bool {
    let device = volume.device();
    device.is_autodiff()
        && device.inner() == Device::flex()
        && volume.dtype() == DType::F32
        && coords.dtype() == DType::F32
        && offsets.is_none_or(|o| o.dtype() == DType::F32)
}

type Backend = Autodiff<Flex, NoCheckpointing>;

/// The lookup of [`crate::correlation::CorrelationVolume::lookup`]: `volume`
/// `[B·h·w, h·w]`, `coords` `[B, h, w, 2]`, `offsets` `[B, 2Z, h, w]`
/// (zeros where `None`) → `[B, Z, h, w]`, differentiable in all three.
/// Call only where [`applies`].
pub fn lookup_autodiff(volume: Tensor<2>, coords: Tensor<4>, offsets: Option<Tensor<4>>, [b, h, w]: [usize; 3], radius: usize) -> Tensor<4> {
    let z = (2 * radius + 1).pow(2);
    let device = coords.device();
    let offsets = offsets.unwrap_or_else(|| Tensor::zeros([b, 2 * z, h, w], &device));
    let volume = volume.try_into_primitive::<Backend>().expect("an autodiff flex tensor (checked by `applies`)");
    let primitive = |t: Tensor<4>| t.try_into_primitive::<Backend>().expect("an autodiff flex tensor (checked by `applies`)");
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
            let d_coords = d_position
                .chunks_exact(2 * z)
                .flat_map(|d| [d.iter().step_by(2).sum::<f32>(), d.iter().skip(1).step_by(2).sum::<f32>()])
                .collect();
            grads.register::<Flex>(node.id, tensor(d_coords, vec![b, h, w, 2]));
        }
        if let Some(node) = node_offsets {
            // Plane 2z of `[B, 2Z, h, w]` is ∂/∂x of sample z, plane 2z + 1 ∂/∂y.
            let d_offsets = transpose_samples(&d_position, b, hw, 2 * z);
            grads.register::<Flex>(node.id, tensor(d_offsets, vec![b, 2 * z, h, w]));
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Bool, Distribution};

    use super::*;
    use crate::test_util::relative_l2 as rel;
    use crate::correlation::CorrelationVolume;


    /// Against the gather version on the same autodiff device, through the
    /// volume's matmul: samples inside, across and outside the grid edges,
    /// projections behind the camera (−1e4), with and without offsets. The
    /// output within 1e-5 per element, the gradients of both feature maps,
    /// the coordinates and the offsets within 1e-5 relative L2.
    #[test]
    fn training_lookup_matches_the_gather_version_with_gradients() {
        let device = Device::flex().autodiff();
        let (b, f, h, w, radius) = (2, 8, 5, 7, 2);
        let z = (2 * radius + 1) * (2 * radius + 1);
        let normal = Distribution::Normal(0.0, 1.0);
        let f0 = Tensor::<4>::random([b, f, h, w], normal, &device).require_grad();
        let f1 = Tensor::<4>::random([b, f, h, w], normal, &device).require_grad();
        let xy = Tensor::<4>::random([b, h, w, 2], Distribution::Uniform(-3.0, 9.0), &device);
        let behind: Vec<bool> = (0..b * h * w * 2).map(|i| (i / 2) % 3 == 0).collect();
        let mask = Tensor::<4, Bool>::from_data(TensorData::new(behind, [b, h, w, 2]), &device);
        let coords = xy.mask_fill(mask, -1e4).detach().require_grad();
        let offsets = Tensor::<4>::random([b, 2 * z, h, w], Distribution::Normal(0.0, 1.5), &device).require_grad();
        let g = Tensor::<4>::random([b, z, h, w], normal, &device);
        for with_offsets in [false, true] {
            // One graph each: burn's backward consumes the graph it runs.
            let volume = || CorrelationVolume::new(f0.clone(), f1.clone());
            let off = with_offsets.then(|| offsets.clone());
            let ours_volume = volume();
            assert!(applies(&ours_volume.volume, &coords, off.as_ref()));
            let ours = ours_volume.lookup(coords.clone(), off.clone(), radius);
            let gather = volume().lookup_gather(coords.clone(), off, radius);
            let err = (ours.clone() - gather.clone()).abs().max().into_scalar::<f32>();
            assert!(err < 1e-5, "lookups differ by {err}");
            let grads_ours = (ours * g.clone()).sum().backward();
            let grads_gather = (gather * g.clone()).sum().backward();
            let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
            for (name, t) in [("reference features", &f0), ("source features", &f1), ("coordinates", &coords)] {
                let e = rel(grad(t, &grads_ours), grad(t, &grads_gather));
                assert!(e < 1e-5, "{name} (offsets: {with_offsets}): gradients differ by {e} (relative L2)");
            }
            if with_offsets {
                let e = rel(grad(&offsets, &grads_ours), grad(&offsets, &grads_gather));
                assert!(e < 1e-5, "offset gradients differ by {e} (relative L2)");
            }
        }
    }

    #[test]
    fn only_for_flex_autodiff_in_f32() {
        let autodiff = Device::flex().autodiff();
        let (v, c) = (Tensor::<2>::zeros([4, 4], &autodiff), Tensor::<4>::zeros([1, 2, 2, 2], &autodiff));
        assert!(applies(&v, &c, None));
        let flex = Device::flex();
        assert!(!applies(&Tensor::<2>::zeros([4, 4], &flex), &Tensor::<4>::zeros([1, 2, 2, 2], &flex), None), "no autodiff");
        #[allow(deprecated)]
        let ndarray = Device::ndarray().autodiff();
        assert!(!applies(&Tensor::<2>::zeros([4, 4], &ndarray), &Tensor::<4>::zeros([1, 2, 2, 2], &ndarray), None), "ndarray");
    }
}
