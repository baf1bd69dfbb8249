//! Stride-1 convolution for f32 inference on flex, as k_h·k_w accumulated
//! GEMMs over shifted views of one zero-padded copy of the input.
//!
//! Why: burn-flex convolves through an im2col matrix built tile by tile, and
//! at this model's shapes the copies and the small per-tile GEMMs around it
//! run at a fraction of what gemm alone reaches (BENCHMARKS.md, "Kernels
//! and profiles"). Here nothing is rearranged: with the padded image laid
//! out row after row (width W + pad), the input a kernel tap (i, j) reads for
//! output pixel q sits at q + i·W_padded + j, so the tap is one GEMM of the
//! weights' [C_out, C_in] slice with a strided view of the padded input. The
//! output is computed on the padded width; its extra columns (garbage that
//! wraps into the next row) are dropped when the result is copied out.
//!
//! Its autodiff version, with its own backward, is
//! [`crate::shifted_conv_grad`].

use std::cell::RefCell;
use std::ops::Range;

use burn::tensor::{Tensor, TensorData};

use crate::flex::{f32s, read_flex};
use rayon::prelude::*;

/// Input channels below which burn's convolution is faster: each tap's
/// GEMM does only C_in multiply-adds per output element it reads and writes.
pub const MIN_CHANNELS_IN: usize = 16;

/// Whether [`conv2d_shifted`] takes a convolution of this weight shape
/// `[C_out, C_in, k_h, k_w]`: stride and dilation 1, one group, enough input
/// channels. (It is for f32 inference on flex: the caller's choice.)
pub fn takes(weight: [usize; 4], stride: [usize; 2], dilation: [usize; 2], groups: usize) -> bool {
    stride == [1, 1] && dilation == [1, 1] && groups == 1 && weight[1] >= MIN_CHANNELS_IN
}

/// `[B, C_in, H, W]` ⊛ `[C_out, C_in, k_h, k_w]` + bias with padding
/// `[(top, bottom), (left, right)]`, stride 1, f32 on flex without autodiff.
/// Call only where it [`takes`] the weight.
pub fn conv2d_shifted(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, padding: [(usize, usize); 2]) -> Tensor<4> {
    let device = x.device();
    let [b, cin, h, w] = x.dims();
    // Read in place: the inputs are often shared with the caller, and
    // `into_data` would copy them.
    let x = read_flex(x);
    let weight = read_flex(weight);
    let bias = bias.map(read_flex);
    let (out, shape) =
        conv_parts(&[Part::whole(f32s(&x), cin, h * w)], [b, h, w], f32s(&weight), &weight.layout().shape().dims::<4>(), bias.as_ref().map(f32s), padding);
    Tensor::from_data(TensorData::new(out, shape), &device)
}

/// `channels` planes per image, images `image_stride` apart in `data`.
pub(crate) struct Part<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub image_stride: usize,
}

impl<'a> Part<'a> {
    /// A whole `[B, channels, plane]` tensor.
    pub fn whole(data: &'a [f32], channels: usize, plane: usize) -> Self {
        Self { data, channels, image_stride: channels * plane }
    }
}

/// The convolution of the channel-wise concatenation of `parts` without
/// building it: the parts are copied side by side into the padded buffer,
/// or, where no copy is needed, each runs its own GEMMs against its slice
/// of the weight. Returns the `[B, C_out, H_out, W_out]` output.
pub(crate) fn conv_parts(
    parts: &[Part],
    [b, h, w]: [usize; 3],
    weight: &[f32],
    &[cout, cin, kh, kw]: &[usize; 4],
    bias: Option<&[f32]>,
    [(top, bottom), (left, right)]: [(usize, usize); 2],
) -> (Vec<f32>, [usize; 4]) {
    let total: usize = parts.iter().map(|p| p.channels).sum();
    assert_eq!(total, cin, "convolution of {total} input channels with a weight for {cin}");
    for p in parts {
        assert!(p.data.len() >= (b - 1) * p.image_stride + p.channels * h * w, "an input part is too short");
    }
    let (hp, wp) = (h + top + bottom, w + left + right);
    assert!(hp >= kh && wp >= kw, "padded input {hp}×{wp} smaller than the kernel {kh}×{kw}");
    let (ho, wo) = (hp - kh + 1, wp - kw + 1);
    let taps = kh * kw;

    let mut out = vec![0f32; b * cout * ho * wo];
    let image_out = cout * ho * wo;
    // The bias starts each sum, so that no pass over the output adds it.
    let fill_bias = |dst: &mut [f32], stride: usize| {
        for (o, channel) in dst.chunks_exact_mut(stride).enumerate() {
            channel.fill(bias.map_or(0.0, |b| b[o]));
        }
    };
    for (n, output) in out.chunks_exact_mut(image_out).enumerate() {
        let images = parts.iter().map(|p| (&p.data[n * p.image_stride..][..p.channels * h * w], p.channels));
        if kw == 1 && left == 0 && right == 0 {
            fill_bias(output, ho * wo);
            // Output rows are input rows: each tap is a GEMM of the input
            // straight into the output, over the rows it reaches.
            let tap_list: Vec<Tap> = (0..kh)
                .map(|i| Tap {
                    input_offset: (i as isize - top as isize) * w as isize,
                    weight_tap: i,
                    pixels: top.saturating_sub(i) * w..ho.min((h + top).saturating_sub(i)) * w,
                })
                .collect();
            let mut c0 = 0;
            for (image, c) in images {
                convolve(output, ho * wo, cout, image, h * w, &weight[c0 * taps..], c, cin, taps, &tap_list);
                c0 += c;
            }
            continue;
        }
        // Otherwise on the padded width: see the module comment.
        let plane = hp * wp;
        let q = ho * wp;
        with_scratch(|(padded, acc)| {
            // `kw` extra zeros: the last channel's last taps read past its plane.
            padded.resize(cin * plane + kw, 0.0);
            padded[cin * plane..].fill(0.0);
            let mut rest = &mut padded[..cin * plane];
            for (image, c) in images {
                let (these, others) = rest.split_at_mut(c * plane);
                rest = others;
                pad_planes(these, image, [h, w], [hp, wp], [top, left]);
            }
            acc.resize(cout * q, 0.0);
            fill_bias(acc, q);
            let tap_list: Vec<Tap> = (0..taps).map(|t| Tap { input_offset: ((t / kw) * wp + t % kw) as isize, weight_tap: t, pixels: 0..q }).collect();
            convolve(acc, q, cout, padded, plane, weight, cin, cin, taps, &tap_list);
            output.par_chunks_exact_mut(ho * wo).zip(acc.par_chunks_exact(q)).for_each(|(dst, src)| {
                for (d, s) in dst.chunks_exact_mut(wo).zip(src.chunks_exact(wp)) {
                    d.copy_from_slice(&s[..wo]);
                }
            });
        });
    }
    (out, [b, cout, ho, wo])
}

/// Copies `[C, h, w]` planes into the middle of zeroed `[C, hp, wp]` ones,
/// `top` rows and `left` columns in.
pub(crate) fn pad_planes(dst: &mut [f32], src: &[f32], [h, w]: [usize; 2], [hp, wp]: [usize; 2], [top, left]: [usize; 2]) {
    // Per channel in parallel: one thread's copies leave the second core idle.
    dst.par_chunks_exact_mut(hp * wp).zip(src.par_chunks_exact(h * w)).for_each(|(plane, channel)| {
        plane.fill(0.0);
        for (y, row) in channel.chunks_exact(w).enumerate() {
            plane[(y + top) * wp + left..][..w].copy_from_slice(row);
        }
    });
}

/// One kernel tap: output pixel r reads input pixel r + `input_offset`, for
/// r in `pixels` (elsewhere the tap falls on zero padding).
struct Tap {
    input_offset: isize,
    weight_tap: usize,
    pixels: Range<usize>,
}

/// Output pixels per GEMM: a chunk's output (64–384 channels) stays in
/// the cache across all taps. Larger chunks spill it, smaller ones pack the
/// weights more often.
const CHUNK_PIXELS: usize = 2048;

/// dst[o][r] += Σ_taps Σ_c weight[o][c][tap] · input[c][r + offset]: chunks of
/// output pixels in parallel on rayon's pool, each one GEMM per tap on one
/// thread. Channels lie `dst_stride` / `input_stride` apart; `weight` starts
/// at this input's first channel of a `[C_out, weight_cin, taps]` weight.
#[allow(clippy::too_many_arguments)]
fn convolve(
    dst: &mut [f32],
    dst_stride: usize,
    cout: usize,
    input: &[f32],
    input_stride: usize,
    weight: &[f32],
    cin: usize,
    weight_cin: usize,
    taps: usize,
    tap_list: &[Tap],
) {
    let pixels = dst_stride;
    assert!(dst.len() >= cout * dst_stride, "GEMM output out of bounds");
    assert!(cin <= weight_cin && weight.len() >= (cout - 1) * weight_cin * taps + cin * taps, "GEMM weight out of bounds");
    for t in tap_list {
        let (start, end) = (t.pixels.start as isize + t.input_offset, t.pixels.end as isize + t.input_offset);
        assert!(t.weight_tap < taps && t.pixels.end <= pixels, "tap out of bounds");
        assert!(t.pixels.is_empty() || (start >= 0 && (cin - 1) * input_stride + end as usize <= input.len()), "GEMM input out of bounds");
    }
    let chunk = CHUNK_PIXELS.min(pixels.div_ceil(rayon::current_num_threads())).max(1);
    let dst = SharedMut(dst.as_mut_ptr());
    (0..pixels.div_ceil(chunk)).into_par_iter().for_each(|c| {
        let chunk = c * chunk..((c + 1) * chunk).min(pixels);
        for t in tap_list {
            let (a, b) = (chunk.start.max(t.pixels.start), chunk.end.min(t.pixels.end));
            if a >= b {
                continue;
            }
            // SAFETY: the asserts above bound every element read; the
            // chunks write disjoint pixel ranges of each output channel.
            unsafe {
                gemm_accumulate(
                    [b - a, cout, cin],
                    (dst.at(a), dst_stride as isize, 1),
                    (input.as_ptr().offset(a as isize + t.input_offset), input_stride as isize, 1),
                    (weight.as_ptr().add(t.weight_tap), (weight_cin * taps) as isize, taps as isize),
                );
            }
        }
    });
}

/// dst += lhs · rhs for `[m, n, k]`, single-threaded (the callers split the
/// work between threads themselves). Each operand is (pointer, column
/// stride, row stride), as gemm takes them.
///
/// # Safety
/// Every element the strides reach must lie in its allocation; `dst` must
/// not overlap the operands or another thread's writes.
pub(crate) unsafe fn gemm_accumulate(
    [m, n, k]: [usize; 3],
    (dst, dst_cs, dst_rs): (*mut f32, isize, isize),
    (lhs, lhs_cs, lhs_rs): (*const f32, isize, isize),
    (rhs, rhs_cs, rhs_rs): (*const f32, isize, isize),
) {
    unsafe {
        gemm::gemm(m, n, k, dst, dst_cs, dst_rs, true, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs, 1.0, 1.0, false, false, false, gemm::Parallelism::None);
    }
}

/// The output pointer shared by the chunks, which write disjoint elements.
struct SharedMut(*mut f32);
unsafe impl Sync for SharedMut {}
impl SharedMut {
    /// A method, so that closures capture the wrapper and not the raw pointer.
    fn at(&self, offset: usize) -> *mut f32 {
        unsafe { self.0.add(offset) }
    }
}

thread_local! {
    /// The padded input and the accumulator, kept between calls: fresh
    /// buffers of this size cost as much in page faults as the copies.
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// This thread's scratch buffers, or fresh ones where they are in use (a
/// convolution called from a rayon job that this thread picked up while
/// waiting inside another).
fn with_scratch<R>(f: impl FnOnce(&mut (Vec<f32>, Vec<f32>)) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => f(&mut scratch),
        Err(_) => f(&mut (Vec::new(), Vec::new())),
    })
}

/// The geometries both convolutions' tests cover, (batch, C_in, C_out, h,
/// w, kernel, padding): same padding, the GRU's separable kernels, no
/// padding, asymmetric kernels and padding.
#[cfg(test)]
pub(crate) type TestGeometry = (usize, usize, usize, usize, usize, [usize; 2], [(usize, usize); 2]);
#[cfg(test)]
pub(crate) const TEST_GEOMETRIES: &[TestGeometry] = &[
    (1, 256, 192, 12, 16, [3, 3], [(1, 1), (1, 1)]),
    (2, 16, 17, 7, 9, [3, 3], [(1, 1), (1, 1)]),
    (1, 32, 8, 10, 6, [7, 7], [(3, 3), (3, 3)]),
    (2, 48, 32, 6, 8, [1, 5], [(0, 0), (2, 2)]),
    (2, 48, 32, 6, 8, [5, 1], [(2, 2), (0, 0)]),
    (3, 20, 5, 5, 7, [1, 1], [(0, 0), (0, 0)]),
    (1, 24, 6, 8, 8, [3, 3], [(0, 0), (0, 0)]),
    (1, 24, 6, 8, 8, [3, 2], [(2, 0), (1, 0)]),
    (1, 24, 6, 9, 5, [4, 1], [(0, 3), (0, 0)]),
];

#[cfg(test)]
mod tests {
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    use burn::tensor::{Device, Distribution, Tensor};

    use super::*;

    /// Against burn's convolution on flex, every element within 1e-4 of
    /// max(1, |value|) (sums of up to 3,456 products in another order).
    fn check(b: usize, cin: usize, cout: usize, h: usize, w: usize, kernel: [usize; 2], padding: [(usize, usize); 2]) {
        let device = Device::flex();
        let x = Tensor::<4>::random([b, cin, h, w], Distribution::Normal(0.0, 1.0), &device);
        let weight = Tensor::<4>::random([cout, cin, kernel[0], kernel[1]], Distribution::Normal(0.0, 0.1), &device);
        let bias = Tensor::<1>::random([cout], Distribution::Normal(0.0, 1.0), &device);
        assert!(takes(weight.dims(), [1, 1], [1, 1], 1), "{cin}→{cout} {kernel:?} {h}×{w} should take the shifted path");
        let burn_padding = [padding[0].0.max(padding[0].1), padding[1].0.max(padding[1].1)];
        // burn pads symmetrically: pad more, then crop, for asymmetric cases.
        let reference = conv2d(x.clone(), weight.clone(), Some(bias.clone()), ConvOptions::new([1, 1], burn_padding, [1, 1], 1));
        let [_, _, rh, rw] = reference.dims();
        let (oh, ow) = (h + padding[0].0 + padding[0].1 - kernel[0] + 1, w + padding[1].0 + padding[1].1 - kernel[1] + 1);
        let (dy, dx) = (burn_padding[0] - padding[0].0, burn_padding[1] - padding[1].0);
        assert!(dy + oh <= rh && dx + ow <= rw);
        let reference = reference.slice([0..b, 0..cout, dy..dy + oh, dx..dx + ow]);
        let ours = conv2d_shifted(x, weight, Some(bias), padding);
        assert_eq!(ours.dims(), [b, cout, oh, ow]);
        let scale = reference.clone().abs().clamp_min(1.0);
        let err = ((ours - reference).abs() / scale).max().into_scalar::<f32>();
        assert!(err < 1e-4, "{cin}→{cout} {kernel:?} {padding:?}: error {err}");
    }

    #[test]
    fn matches_burn_on_every_test_geometry() {
        for &(b, cin, cout, h, w, kernel, padding) in TEST_GEOMETRIES {
            check(b, cin, cout, h, w, kernel, padding);
        }
    }

    #[test]
    fn shared_and_strided_inputs_read_correctly() {
        // A view (a permuted tensor) and a tensor the caller keeps using.
        let device = Device::flex();
        let x = Tensor::<4>::random([1, 8, 6, 32], Distribution::Normal(0.0, 1.0), &device).permute([0, 3, 1, 2]);
        let weight = Tensor::<4>::random([4, 32, 3, 3], Distribution::Normal(0.0, 0.1), &device);
        let reference = conv2d(x.clone(), weight.clone(), None, ConvOptions::new([1, 1], [1, 1], [1, 1], 1));
        let ours = conv2d_shifted(x.clone(), weight, None, [(1, 1), (1, 1)]);
        let err = (ours - reference).abs().max().into_scalar::<f32>();
        assert!(err < 1e-4, "error {err}");
        assert_eq!(x.dims(), [1, 32, 8, 6]);
    }

    #[test]
    fn takes_stride_one_convolutions_with_enough_channels() {
        assert!(takes([8, 32, 3, 3], [1, 1], [1, 1], 1));
        assert!(!takes([8, 32, 3, 3], [2, 2], [1, 1], 1), "strided");
        assert!(!takes([8, 32, 3, 3], [1, 1], [2, 2], 1), "dilated");
        assert!(!takes([8, 32, 3, 3], [1, 1], [1, 1], 2), "grouped");
        assert!(!takes([8, 8, 3, 3], [1, 1], [1, 1], 1), "too few channels");
    }
}
