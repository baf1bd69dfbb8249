//! Reading burn tensors on flex as plain f32 slices, and making them back.

use burn::tensor::Tensor;
use burn_flex::{Flex, FlexTensor};

/// Elements per task of the element-wise passes beside the convolutions:
/// large enough to amortise a task, small enough to split a single image's
/// map between the cores.
pub const ELEMENTWISE_CHUNK: usize = 1 << 15;

/// A flex tensor's contiguous storage, read in place where it already is.
/// The caller has chosen a flex path for it (the model's seam does).
pub fn read_flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    contiguous(t.try_into_primitive::<Flex>().expect("a flex tensor (the caller chose a flex path)"))
}

/// `t` itself where its f32 storage is already contiguous, else a copy.
pub fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() {
        t
    } else {
        t.to_contiguous()
    }
}

pub fn f32s(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("f32 storage")
}
