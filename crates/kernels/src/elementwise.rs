//! Element-wise steps of f32 inference on flex as one parallel pass each,
//! where burn makes a pass (and a fresh map) per operation.

use burn::tensor::{Tensor, TensorData};
use burn_flex::Flex;
use rayon::prelude::*;

use crate::flex::{f32s, read_flex, ELEMENTWISE_CHUNK};

/// ReLU(x + y), the residual join, into y's buffer where y is not shared
/// (burn makes two passes and two fresh maps, each as large as a stage's
/// whole activation). Both `[B, C, H, W]` of one shape.
pub fn add_relu(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    assert_eq!(x.dims(), y.dims(), "a residual join of two shapes");
    let x = read_flex(x);
    let mut y = read_flex(y);
    let ys: &mut [f32] = y.storage_mut();
    ys.par_chunks_mut(ELEMENTWISE_CHUNK).zip(f32s(&x).par_chunks(ELEMENTWISE_CHUNK)).for_each(|(y, x)| {
        y.iter_mut().zip(x).for_each(|(y, &x)| *y = (*y + x).max(0.0));
    });
    Tensor::<4>::from_primitive::<Flex>(y)
}

/// y = a·x + d per channel (`a`, `d` of `C` values), then a ReLU if
/// `then_relu`, in one pass: a BatchNorm with its running statistics.
pub fn channel_affine(x: Tensor<4>, a: &[f32], d: &[f32], then_relu: bool) -> Tensor<4> {
    let device = x.device();
    let [b, c, h, w] = x.dims();
    assert!(a.len() == c && d.len() == c, "{} and {} affine values for {c} channels", a.len(), d.len());
    let x = read_flex(x);
    let mut y = vec![0f32; b * c * h * w];
    y.par_chunks_exact_mut(h * w).zip(f32s(&x).par_chunks_exact(h * w)).enumerate().for_each(|(k, (y, x))| {
        let (a, d) = (a[k % c], d[k % c]);
        if then_relu {
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = (a * x + d).max(0.0));
        } else {
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = a * x + d);
        }
    });
    Tensor::from_data(TensorData::new(y, [b, c, h, w]), &device)
}

#[cfg(test)]
mod tests {
    use burn::tensor::activation::relu;
    use burn::tensor::{Device, Distribution};

    use super::*;

    /// The one-pass residual join equals relu(x + y) exactly, and leaves a
    /// y that is still shared untouched.
    #[test]
    fn add_relu_matches_burn_and_respects_shared_inputs() {
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 3, 40, 50], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<4>::random([2, 3, 40, 50], Distribution::Normal(0.0, 1.0), &device);
        let kept = y.clone();
        let before = kept.clone().into_data();
        let ours = add_relu(x.clone(), y.clone());
        assert_eq!(ours.into_data(), relu(x + y).into_data());
        assert_eq!(kept.into_data(), before);
    }

    /// The affine pass against burn's multiply-add per channel, exactly
    /// (the same two operations per element), with and without the ReLU.
    #[test]
    fn channel_affine_matches_burn() {
        let device = Device::flex();
        let x = Tensor::<4>::random([3, 4, 5, 7], Distribution::Normal(2.0, 2.0), &device);
        let (a, d) = ([0.5f32, -1.0, 2.0, 0.1], [1.0f32, 0.0, -3.0, 0.25]);
        let at = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [4]), &device).reshape([1, 4, 1, 1]);
        let reference = x.clone() * at(&a) + at(&d);
        let err = |o: Tensor<4>, r: Tensor<4>| (o - r).abs().max().into_scalar::<f32>();
        assert!(err(channel_affine(x.clone(), &a, &d, false), reference.clone()) < 1e-6);
        assert!(err(channel_affine(x, &a, &d, true), relu(reference)) < 1e-6);
    }
}
