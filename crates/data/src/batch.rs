//! Batching samples into burn tensors.

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{DataError, Result};
use crate::sample::{Image, MultiViewSample, SampleId};

/// ImageNet channel means (RGB), applied when batching.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// (v − mean) · (1 / std) per channel of a [0, 1] image, CHW: what
/// batching applies (on the device), here on the host.
pub fn normalise_imagenet(img: &Image) -> Vec<f32> {
    let plane = img.width * img.height;
    img.data.iter().enumerate().map(|(i, v)| (v - IMAGENET_MEAN[i / plane]) * (1.0 / IMAGENET_STD[i / plane])).collect()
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
}

impl Default for MultiViewBatcher {
    fn default() -> Self {
        Self { normalise: true }
    }
}

/// A batch as plain host buffers: everything [`MultiViewBatcher`] computes
/// (checks, poses, masks) without touching a device, so loader threads can
/// do it; [`HostBatch::to_tensors`] then moves the data and normalises the
/// images with tensor ops (the backend's kernels are built at opt-level 3,
/// this crate at 1).
#[derive(Clone, Debug, PartialEq)]
pub struct HostBatch {
    /// (B, N, H, W).
    pub dims: (usize, usize, usize, usize),
    /// Whether `to_tensors` applies ImageNet normalisation.
    pub normalise: bool,
    /// `[B, 3, H, W]`, in [0, 1].
    pub reference: Vec<f32>,
    /// `[B, N, 3, H, W]`, in [0, 1].
    pub sources: Vec<f32>,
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
        let mut reference = Tensor::<4>::from_data(TensorData::new(self.reference, [b, 3, h, w]), device);
        let mut sources = Tensor::<5>::from_data(TensorData::new(self.sources, [b, n, 3, h, w]), device);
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
        let mut out = HostBatch {
            dims: (b, n, h, w),
            normalise: self.normalise,
            reference: Vec::with_capacity(b * 3 * h * w),
            sources: Vec::with_capacity(b * n * 3 * h * w),
            intrinsics: Vec::with_capacity(b * (n + 1) * 9),
            poses: Vec::with_capacity(b * n * 16),
            depth: Vec::with_capacity(b * h * w),
            valid: Vec::with_capacity(b * h * w),
            scales: items.iter().map(|s| s.scale).collect(),
            ids: items.iter().map(|s| s.id.clone()).collect(),
        };
        for s in items {
            out.reference.extend_from_slice(&s.reference.data);
            for src in &s.sources {
                out.sources.extend_from_slice(&src.data);
            }
            out.intrinsics.extend(s.intrinsics.iter().flatten().flatten().map(|&v| v as f32));
            out.poses.extend(s.poses().iter().flatten().flatten().map(|&v| v as f32));
            out.depth.extend(s.depth.values.iter().zip(&s.depth.valid).map(|(&d, &ok)| if ok { d } else { 0.0 }));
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
    fn mismatched_samples_are_refused() {
        let err = MultiViewBatcher::default().try_batch(&[sample(4, 3, 2, 0.0), sample(4, 3, 1, 0.0)], &Device::flex()).unwrap_err();
        assert!(err.to_string().contains("resize or crop before batching"));
        assert!(MultiViewBatcher::default().try_batch(&[], &Device::flex()).is_err());
    }
}
