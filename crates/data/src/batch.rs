//! Batching samples into burn tensors.

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{DType, Device, Int, Tensor, TensorCreationOptions, TensorData};

use crate::error::{DataError, Result};
use crate::sample::{Image, MultiViewSample, SampleId};

/// ImageNet channel means (RGB), applied when batching.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// (v − mean) · (1 / std) per channel of a [0, 1] image, CHW: what
/// batching applies (on the device), here on the host.
pub fn normalise_imagenet(img: &Image) -> Vec<f32> {
    let mut out = Vec::with_capacity(img.data.len());
    normalise_imagenet_into(img, &mut out);
    out
}

/// [`normalise_imagenet`] appended to `out` (the loader's workers fill a
/// batch's buffer with it).
fn normalise_imagenet_into(img: &Image, out: &mut Vec<f32>) {
    let plane = img.width * img.height;
    for (c, values) in img.data.chunks_exact(plane).enumerate() {
        let inv_std = 1.0 / IMAGENET_STD[c];
        out.extend(values.iter().map(|&v| (v - IMAGENET_MEAN[c]) * inv_std));
    }
}

/// A batch of B samples with N sources each, all H×W.
#[derive(Clone, Debug)]
pub struct MultiViewBatch {
    /// Reference images `[B, 3, H, W]` (normalised if the batcher says so).
    pub reference: Tensor<4>,
    /// Source images `[B, N, 3, H, W]`.
    pub sources: Tensor<5>,
    /// K of every view `[B, N+1, 3, 3]`, reference first.
    pub intrinsics: Tensor<4>,
    /// T_src_from_ref `[B, N, 4, 4]`.
    pub poses: Tensor<4>,
    /// Ground-truth depth `[B, 1, H, W]`, 0 where invalid.
    pub depth: Tensor<4>,
    /// Validity `[B, 1, H, W]` as 0/1 floats.
    pub valid: Tensor<4>,
    /// Per sample, the factor its depths were divided by (pose normalisation).
    pub scales: Vec<f64>,
    /// Per sample, where it comes from.
    pub ids: Vec<SampleId>,
}

/// Builds [`MultiViewBatch`]es; implements burn's [`Batcher`].
#[derive(Clone, Debug)]
pub struct MultiViewBatcher {
    /// Apply ImageNet normalisation to the images (RAMDepth: yes).
    pub normalise: bool,
    /// How the images travel to the device.
    pub images: ImageTransfer,
}

/// How a batch's images travel from the loader to the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageTransfer {
    /// The sample's floats, exactly, normalised on the device (evaluation
    /// and prediction).
    Float,
    /// 8-bit values (round(v · 255)), a quarter of the bytes, widened and
    /// normalised on the device: training on a GPU.
    EightBit,
    /// Normalised on the host, by the loader's workers, so that a CPU
    /// device takes the floats as they are: training on the CPU, where the
    /// device's work would be the training thread's.
    HostNormalised,
}

impl Default for MultiViewBatcher {
    fn default() -> Self {
        Self { normalise: true, images: ImageTransfer::Float }
    }
}

impl MultiViewBatcher {
    /// The training batcher for a CPU device (`cpu`) or another:
    /// normalised images, normalised by the workers for the CPU, sent as
    /// 8-bit to the others.
    pub fn training(cpu: bool) -> Self {
        Self { normalise: true, images: if cpu { ImageTransfer::HostNormalised } else { ImageTransfer::EightBit } }
    }
}

/// A batch's images on the host: floats, or 8-bit.
#[derive(Clone, Debug, PartialEq)]
pub enum Pixels {
    /// Values in [0, 1], or normalised already where the batch says it
    /// needs no normalisation ([`ImageTransfer::HostNormalised`]).
    Float(Vec<f32>),
    /// round(v · 255), clamped; v = value / 255 on the device.
    EightBit(Vec<u8>),
}

impl Pixels {
    fn len(&self) -> usize {
        match self {
            Self::Float(v) => v.len(),
            Self::EightBit(v) => v.len(),
        }
    }

    /// Values `range` (for a share of a batch).
    fn slice(&self, range: std::ops::Range<usize>) -> Self {
        match self {
            Self::Float(v) => Self::Float(v[range].to_vec()),
            Self::EightBit(v) => Self::EightBit(v[range].to_vec()),
        }
    }

    /// A `D`-dimensional float tensor of shape `shape` on `device`, in
    /// [0, 1]. 8-bit values go to the device as bytes and are divided
    /// there: as a byte tensor where the device holds bytes, else packed
    /// four to a 32-bit word and unpacked on the device (WGSL, wgpu's
    /// shading language, has no 8-bit type).
    fn into_tensor<const D: usize>(self, shape: [usize; D], device: &Device) -> Tensor<D> {
        let bytes = match self {
            Self::Float(v) => return Tensor::from_data(TensorData::new(v, shape), device),
            Self::EightBit(v) => v,
        };
        let widened = if holds_bytes(device) {
            Tensor::<D, Int>::from_data(TensorData::new(bytes, shape), TensorCreationOptions::new(device.clone()).with_dtype(DType::U8)).float()
        } else {
            unpack_words(&bytes, device).reshape(shape)
        };
        widened / 255.0
    }
}

/// `bytes` packed little-endian four to an i32 word (zero-padded), sent,
/// and unpacked on the device into one float per byte.
fn unpack_words(bytes: &[u8], device: &Device) -> Tensor<1> {
    let words: Vec<i32> = bytes.chunks(4).map(|c| i32::from_le_bytes(std::array::from_fn(|k| c.get(k).copied().unwrap_or(0)))).collect();
    let n = words.len();
    let packed = Tensor::<1, Int>::from_data(TensorData::new(words, [n]), TensorCreationOptions::new(device.clone()).with_dtype(DType::I32));
    // Byte k of word i is value 4i + k; the mask undoes the arithmetic shift's sign.
    let parts: Vec<Tensor<1, Int>> = (0..4).map(|k| packed.clone().bitwise_right_shift_scalar(8 * k).bitwise_and_scalar(255)).collect();
    Tensor::<1, Int>::stack::<2>(parts, 1).reshape([4 * n]).slice(0..bytes.len()).float()
}

/// Whether `device` stores 8-bit values and converts them to floats (a
/// GPU may do no arithmetic on bytes and still hold them: Vulkan's
/// llvmpipe is such a device).
pub fn holds_bytes(device: &Device) -> bool {
    use burn_backend::{Backend, DTypeUsage};
    burn_dispatch::Dispatch::dtype_usage(device.as_dispatch(), DType::U8).contains(DTypeUsage::Storage)
}

/// A batch as plain host buffers: everything [`MultiViewBatcher`] computes
/// (checks, poses, masks) without touching a device, so loader threads can
/// do it; [`HostBatch::to_tensors`] then moves the data and normalises the
/// images with tensor ops on the device.
#[derive(Clone, Debug, PartialEq)]
pub struct HostBatch {
    /// (B, N, H, W).
    pub dims: (usize, usize, usize, usize),
    /// Whether `to_tensors` applies ImageNet normalisation.
    pub normalise: bool,
    /// `[B, 3, H, W]`.
    pub reference: Pixels,
    /// `[B, N, 3, H, W]`.
    pub sources: Pixels,
    /// `[B, N+1, 3, 3]`.
    pub intrinsics: Vec<f32>,
    /// `[B, N, 4, 4]`.
    pub poses: Vec<f32>,
    /// `[B, 1, H, W]`.
    pub depth: Vec<f32>,
    /// `[B, 1, H, W]`, 0/1.
    pub valid: Vec<f32>,
    /// Per-sample scales.
    pub scales: Vec<f64>,
    /// Per-sample ids.
    pub ids: Vec<SampleId>,
}

impl HostBatch {
    /// The tensors on `device`, images normalised if `normalise`.
    pub fn to_tensors(self, device: &Device) -> MultiViewBatch {
        let (b, n, h, w) = self.dims;
        let mut reference = self.reference.into_tensor([b, 3, h, w], device);
        let mut sources = self.sources.into_tensor([b, n, 3, h, w], device);
        if self.normalise {
            let inv_std: Vec<f32> = IMAGENET_STD.iter().map(|s| 1.0 / s).collect();
            let mean = Tensor::<1>::from_data(TensorData::new(IMAGENET_MEAN.to_vec(), [3]), device);
            let inv = Tensor::<1>::from_data(TensorData::new(inv_std, [3]), device);
            reference = (reference - mean.clone().reshape([1, 3, 1, 1])) * inv.clone().reshape([1, 3, 1, 1]);
            sources = (sources - mean.reshape([1, 1, 3, 1, 1])) * inv.reshape([1, 1, 3, 1, 1]);
        }
        MultiViewBatch {
            reference,
            sources,
            intrinsics: Tensor::from_data(TensorData::new(self.intrinsics, [b, n + 1, 3, 3]), device),
            poses: Tensor::from_data(TensorData::new(self.poses, [b, n, 4, 4]), device),
            depth: Tensor::from_data(TensorData::new(self.depth, [b, 1, h, w]), device),
            valid: Tensor::from_data(TensorData::new(self.valid, [b, 1, h, w]), device),
            scales: self.scales,
            ids: self.ids,
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.dims.0
    }

    /// Whether the batch holds no sample.
    pub fn is_empty(&self) -> bool {
        self.dims.0 == 0
    }

    /// The batch cut along its samples into `parts` equal shares, in order,
    /// still on the host (so that each can go straight to its own device).
    pub fn split(&self, parts: usize) -> Result<Vec<HostBatch>> {
        let (b, n, h, w) = self.dims;
        if parts == 0 || !b.is_multiple_of(parts) {
            return Err(DataError::Invalid(format!("a batch of {b} samples does not split into {parts} equal shares")));
        }
        let per = b / parts;
        let cut = |len: usize, k: usize| (len / b) * k * per..(len / b) * (k + 1) * per;
        Ok((0..parts)
            .map(|k| HostBatch {
                dims: (per, n, h, w),
                normalise: self.normalise,
                reference: self.reference.slice(cut(self.reference.len(), k)),
                sources: self.sources.slice(cut(self.sources.len(), k)),
                intrinsics: self.intrinsics[cut(self.intrinsics.len(), k)].to_vec(),
                poses: self.poses[cut(self.poses.len(), k)].to_vec(),
                depth: self.depth[cut(self.depth.len(), k)].to_vec(),
                valid: self.valid[cut(self.valid.len(), k)].to_vec(),
                scales: self.scales[k * per..(k + 1) * per].to_vec(),
                ids: self.ids[k * per..(k + 1) * per].to_vec(),
            })
            .collect())
    }
}

/// The reference images and the source images of `items`, each image
/// appended by `push`.
fn gather<T>(items: &[MultiViewSample], push: impl Fn(&Image, &mut Vec<T>)) -> (Vec<T>, Vec<T>) {
    let (b, n) = (items.len(), items[0].num_sources());
    let size = 3 * items[0].width() * items[0].height();
    let (mut reference, mut sources) = (Vec::with_capacity(b * size), Vec::with_capacity(b * n * size));
    for s in items {
        push(&s.reference, &mut reference);
        for src in &s.sources {
            push(src, &mut sources);
        }
    }
    (reference, sources)
}

/// The 8-bit value of a [0, 1] float: round(v · 255), clamped, NaN to 0
/// (the cast to i32 takes NaN to 0). +½ and truncation round as `round`
/// does for these non-negative values; through i32 the conversion
/// vectorises, where `round` and a saturating cast to u8 are a scalar step
/// per value.
fn eight_bit(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as i32 as u8
}

impl MultiViewBatcher {
    /// The host buffers of a batch, or why the samples cannot share one.
    pub fn prepare(&self, items: &[MultiViewSample]) -> Result<HostBatch> {
        let first = items.first().ok_or_else(|| DataError::Invalid("cannot batch zero samples".into()))?;
        let (h, w, n) = (first.height(), first.width(), first.num_sources());
        for s in items {
            s.check().map_err(DataError::Invalid)?;
            if (s.height(), s.width(), s.num_sources()) != (h, w, n) {
                return Err(DataError::Invalid(format!(
                    "{} is {}×{} with {} sources, but {} is {w}×{h} with {n}: resize or crop before batching",
                    s.id,
                    s.width(),
                    s.height(),
                    s.num_sources(),
                    first.id
                )));
            }
        }
        let b = items.len();
        // One pass per image from the sample's floats into the batch's buffer.
        let (reference, sources, normalise) = match self.images {
            ImageTransfer::EightBit => {
                let (reference, sources) = gather(items, |img, out: &mut Vec<u8>| out.extend(img.data.iter().map(|&v| eight_bit(v))));
                (Pixels::EightBit(reference), Pixels::EightBit(sources), self.normalise)
            }
            ImageTransfer::HostNormalised if self.normalise => {
                let (reference, sources) = gather(items, normalise_imagenet_into);
                (Pixels::Float(reference), Pixels::Float(sources), false)
            }
            ImageTransfer::Float | ImageTransfer::HostNormalised => {
                let (reference, sources) = gather(items, |img, out: &mut Vec<f32>| out.extend_from_slice(&img.data));
                (Pixels::Float(reference), Pixels::Float(sources), self.normalise)
            }
        };
        let mut out = HostBatch {
            dims: (b, n, h, w),
            normalise,
            reference,
            sources,
            intrinsics: Vec::with_capacity(b * (n + 1) * 9),
            poses: Vec::with_capacity(b * n * 16),
            depth: Vec::with_capacity(b * h * w),
            valid: Vec::with_capacity(b * h * w),
            scales: items.iter().map(|s| s.scale).collect(),
            ids: items.iter().map(|s| s.id.clone()).collect(),
        };
        for s in items {
            out.intrinsics.extend(s.intrinsics.iter().flatten().flatten().map(|&v| v as f32));
            out.poses.extend(s.poses().iter().flatten().flatten().map(|&v| v as f32));
            // Invalid depth is 0 already (DepthMap's invariant).
            out.depth.extend_from_slice(&s.depth.values);
            out.valid.extend(s.depth.valid.iter().map(|&ok| if ok { 1.0f32 } else { 0.0 }));
        }
        Ok(out)
    }

    /// Batches samples into tensors, or says why they cannot share a batch.
    pub fn try_batch(&self, items: &[MultiViewSample], device: &Device) -> Result<MultiViewBatch> {
        Ok(self.prepare(items)?.to_tensors(device))
    }
}

impl Batcher<MultiViewSample, MultiViewBatch> for MultiViewBatcher {
    /// Panics (burn's trait has no error path) when samples differ in size
    /// or number of sources; use [`MultiViewBatcher::try_batch`] to handle it.
    fn batch(&self, items: Vec<MultiViewSample>, device: &Device) -> MultiViewBatch {
        self.try_batch(&items, device).unwrap_or_else(|e| panic!("batching failed: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::IDENTITY4;
    use crate::sample::{DatasetKind, DepthMap, ViewId};

    fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
        t.to_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    fn sample(w: usize, h: usize, n: usize, fill: f32) -> MultiViewSample {
        let img = Image { width: w, height: h, data: vec![fill; 3 * w * h] };
        let mut raw = vec![2.0; w * h];
        raw[0] = f32::NAN;
        let mut e1 = IDENTITY4;
        e1[0][3] = 0.25;
        let k = [[10.0, 0.0, 2.0], [0.0, 11.0, 1.0], [0.0, 0.0, 1.0]];
        MultiViewSample {
            reference: img.clone(),
            sources: vec![img; n],
            intrinsics: vec![k; n + 1],
            extrinsics: std::iter::once(IDENTITY4).chain(std::iter::repeat_n(e1, n)).collect(),
            depth: DepthMap::from_raw(w, h, raw),
            scale: 1.0,
            id: SampleId { dataset: DatasetKind::Dtu, scene: "scan1".into(), reference: ViewId::new(0), sources: vec![ViewId::new(1); n], light: None },
        }
    }

    #[test]
    fn shapes_normalisation_and_masks() {
        let device = Device::flex();
        let batch = MultiViewBatcher::default().batch(vec![sample(4, 3, 2, 0.485), sample(4, 3, 2, 1.0)], &device);
        assert_eq!(batch.reference.dims(), [2, 3, 3, 4]);
        assert_eq!(batch.sources.dims(), [2, 2, 3, 3, 4]);
        assert_eq!(batch.intrinsics.dims(), [2, 3, 3, 3]);
        assert_eq!(batch.poses.dims(), [2, 2, 4, 4]);
        assert_eq!(batch.depth.dims(), [2, 1, 3, 4]);
        assert_eq!(batch.valid.dims(), [2, 1, 3, 4]);
        let r = host(&batch.reference);
        assert!(r[0].abs() < 1e-6, "R = mean → 0");
        let want = normalise_imagenet(&sample(4, 3, 2, 1.0).reference);
        assert!(r[36..72].iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6));
        assert!((r[36 + 2 * 12 + 5] - (1.0 - 0.406) / 0.225).abs() < 1e-5, "second sample, B channel");
        let v = host(&batch.valid);
        let d = host(&batch.depth);
        assert_eq!((v[0], d[0]), (0.0, 0.0), "NaN depth → invalid, 0");
        assert_eq!((v[1], d[1]), (1.0, 2.0));
        let p = host(&batch.poses);
        assert_eq!(p[3], 0.25, "T_src_from_ref translation x");
        assert_eq!(host(&batch.intrinsics)[4], 11.0);
        assert_eq!(batch.ids.len(), 2);
    }

    #[test]
    fn eight_bit_batches_round_and_normalise_as_the_floats_do() {
        let device = Device::flex();
        // Every 8-bit value as decoded (k / 255), one off-grid value, and out-of-range and NaN values.
        let mut s = sample(16, 16, 1, 0.0);
        for (i, v) in s.reference.data.iter_mut().enumerate() {
            *v = (i % 256) as f32 / 255.0;
        }
        s.reference.data[1] = 0.3 / 255.0;
        s.sources[0].data[..3].copy_from_slice(&[-0.5, 1.5, f32::NAN]);
        s.sources[0].data[3] = 2.5 / 255.0;
        let prepared = MultiViewBatcher::training(false).prepare(std::slice::from_ref(&s)).unwrap();
        let Pixels::EightBit(bytes) = &prepared.reference else { panic!("8-bit reference expected") };
        assert_eq!(bytes[255], 255);
        assert_eq!(bytes[1], 0, "0.3 rounds down");
        let Pixels::EightBit(src) = &prepared.sources else { panic!("8-bit sources expected") };
        assert_eq!(&src[..4], &[0, 255, 0, 3], "clamped, NaN to 0, 2.5 rounds up as `round` does");
        // On the device: the decoded values exactly, then the same normalisation as the float batch.
        let eight = prepared.to_tensors(&device);
        s.reference.data[1] = 0.0;
        let float = MultiViewBatcher::default().try_batch(std::slice::from_ref(&s), &device).unwrap();
        assert_eq!(host(&eight.reference), host(&float.reference), "8-bit values of decoded images are exact");
        // Normalised by the workers for a CPU device: the device's normalisation, to its rounding.
        let on_host = MultiViewBatcher::training(true).prepare(std::slice::from_ref(&s)).unwrap();
        assert!(!on_host.normalise, "nothing left for the device to do");
        let on_host = on_host.to_tensors(&device);
        for (a, b) in [(host(&on_host.reference), host(&float.reference)), (host(&on_host.sources), host(&float.sources))] {
            assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-6 || (x.is_nan() && y.is_nan())));
        }
    }

    #[test]
    fn bytes_packed_in_words_unpack_in_order() {
        // Every value, top bytes above 127 included (an arithmetic shift's sign), and a length not a multiple of 4.
        let bytes: Vec<u8> = (0..=255u8).chain([255, 0, 128]).collect();
        let unpacked = host(&unpack_words(&bytes, &Device::flex()));
        assert_eq!(unpacked, bytes.iter().map(|&b| f32::from(b)).collect::<Vec<_>>());
    }

    #[test]
    fn a_batch_splits_on_the_host_into_its_samples() {
        let samples: Vec<_> = (0..4).map(|i| sample(4, 3, 2, i as f32 / 4.0)).collect();
        for batcher in [MultiViewBatcher::default(), MultiViewBatcher::training(false), MultiViewBatcher::training(true)] {
            let whole = batcher.prepare(&samples).unwrap();
            let halves = whole.split(2).unwrap();
            assert_eq!(halves.len(), 2);
            for (k, half) in halves.iter().enumerate() {
                assert_eq!(half.len(), 2);
                assert_eq!(half, &batcher.prepare(&samples[2 * k..2 * k + 2]).unwrap(), "share {k} is the batch of its samples");
            }
            let err = whole.split(3).unwrap_err().to_string();
            assert!(err.contains("4 samples") && err.contains("3 equal shares"), "{err}");
        }
    }

    #[test]
    fn mismatched_samples_are_refused() {
        let err = MultiViewBatcher::default().try_batch(&[sample(4, 3, 2, 0.0), sample(4, 3, 1, 0.0)], &Device::flex()).unwrap_err();
        assert!(err.to_string().contains("resize or crop before batching"));
        assert!(MultiViewBatcher::default().try_batch(&[], &Device::flex()).is_err());
    }
}
