//! All-pairs correlation volume and its bilinear lookup around the projected
//! pixel (docs/model.md, "Correlation volume" and iteration step 3).

use crate::precision::Part;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::ops::{CorrelationChoice, LookupFrom, Ops};

/// C[p, q] = ⟨F₀(p), Fᵢ(q)⟩ / √F for all pixel pairs of the 1/8 grid.
#[derive(Clone, Debug)]
pub struct CorrelationVolume {
    /// `[B·h·w, h·w]`: row p is the 2-D slice C[p, ·] flattened row-major.
    pub volume: Tensor<2>,
    pub batch: usize,
    pub height: usize,
    pub width: usize,
}

impl CorrelationVolume {
    /// `reference`, `source`: `[B, F, h, w]` features.
    pub fn new(reference: Tensor<4>, source: Tensor<4>) -> Self {
        let [b, f, h, w] = reference.dims();
        let f0 = reference.reshape([b, f, h * w]).swap_dims(1, 2);
        let fi = source.reshape([b, f, h * w]);
        let volume = f0.matmul(fi).div_scalar((f as f32).sqrt()).reshape([b * h * w, h * w]);
        Self { volume, batch: b, height: h, width: w }
    }

    /// Reads `Z = (2r+1)²` samples per reference pixel.
    ///
    /// `coords`: `[B, h, w, 2]` projected pixel (x, y) in the source;
    /// `offsets`: optional `[B, 2Z, h, w]` learned offsets (channel 2z = x,
    /// 2z+1 = y). Sample z = (2r+1)·iy + ix sits at
    /// (x + ix − r + Θ₂z, y + iy − r + Θ₂z₊₁). Returns `[B, Z, h, w]`.
    ///
    /// Bilinear with zeros outside the grid and pixel centres at integer
    /// coordinates, i.e. torch `grid_sample(align_corners=True,
    /// padding_mode="zeros")`. This is burn's composition: four gathers,
    /// whose backward is a scatter-add on every backend; on flex the seam
    /// runs the same arithmetic as one loop over the samples
    /// ([`Ops::lookup`]).
    ///
    /// The in-grid tests are made once per corner column and row, and the
    /// bilinear weights once per axis, rather than once per corner.
    pub fn lookup(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize, ops: &Ops) -> Tensor<4> {
        let grid = [self.batch, self.height, self.width];
        ops.lookup(LookupFrom::Volume(&self.volume), grid, coords, offsets, radius, |coords, offsets| self.lookup_gather(coords, offsets, radius))
    }

    pub fn lookup_gather(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let (b, h, w) = (self.batch, self.height, self.width);
        let z = (2 * radius + 1).pow(2);
        let mut out: Option<Tensor<2>> = None;
        for corner in corners(coords, offsets, radius, [b, h, w]) {
            let v = Part::Lookup.cast(self.volume.clone().gather(1, corner.index)) * corner.weight;
            out = Some(match out {
                Some(o) => o + v,
                None => v,
            });
        }
        Part::Features.cast(out.expect("four corners")).reshape([b, h, w, z]).permute([0, 3, 1, 2])
    }
}

/// One of the four bilinear corners of every sample: the source pixel it
/// reads, row-major in the grid (`[B·h·w, Z]`), and its weight, zero where
/// the corner lies outside the grid.
struct Corner {
    index: Tensor<2, Int>,
    weight: Tensor<2>,
}

/// The corners of the `Z = (2r+1)²` samples around `coords` (plus
/// `offsets`), as [`CorrelationVolume::lookup`] documents them.
fn corners(coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize, [b, h, w]: [usize; 3]) -> [Corner; 4] {
    let side = 2 * radius + 1;
    let z = side * side;
    let device = coords.device();
    // Coordinates, weights and indices in f32 at any precision; only the
    // volume and the result are in the run's precision (`precision`).
    let coords = Part::Lookup.cast(coords);
    let (dx, dy) = window(radius, &device);
    // [B, h, w, 1] + [1, 1, 1, Z] → [B, h, w, Z]
    let mut x = coords.clone().slice_dim(3, 0..1) + dx.reshape([1, 1, 1, z]);
    let mut y = coords.slice_dim(3, 1..2) + dy.reshape([1, 1, 1, z]);
    if let Some(off) = offsets {
        let off = Part::Lookup.cast(off).reshape([b, z, 2, h, w]).permute([0, 3, 4, 1, 2]); // [B, h, w, Z, 2]
        x = x + off.clone().slice_dim(4, 0..1).reshape([b, h, w, z]);
        y = y + off.slice_dim(4, 1..2).reshape([b, h, w, z]);
    }
    let x = x.reshape([b * h * w, z]);
    let y = y.reshape([b * h * w, z]);
    let x0 = x.clone().floor();
    let y0 = y.clone().floor();
    let fx = x - x0.clone();
    let fy = y - y0.clone();
    let x1 = x0.clone().add_scalar(1.0);
    let y1 = y0.clone().add_scalar(1.0);
    let within = |t: &Tensor<2>, last: usize| t.clone().greater_equal_elem(0.0).bool_and(t.clone().lower_equal_elem(last as f32));
    let (in_x0, in_x1, in_y0, in_y1) = (within(&x0, w - 1), within(&x1, w - 1), within(&y0, h - 1), within(&y1, h - 1));
    let col = |t: Tensor<2>| t.clamp(0.0, (w - 1) as f32);
    let row = |t: Tensor<2>| t.clamp(0.0, (h - 1) as f32).mul_scalar(w as f32);
    let (c0, c1, r0, r1) = (col(x0), col(x1), row(y0), row(y1));
    let (wx0, wy0) = (fx.clone().neg().add_scalar(1.0), fy.clone().neg().add_scalar(1.0));
    let corner = |c: Tensor<2>, r: Tensor<2>, wx: Tensor<2>, wy: Tensor<2>, in_x: Tensor<2, burn::tensor::Bool>, in_y: Tensor<2, burn::tensor::Bool>| Corner {
        index: (r + c).int(),
        weight: (wx * wy).mask_fill(in_x.bool_and(in_y).bool_not(), 0.0),
    };
    [
        corner(c0.clone(), r0.clone(), wx0.clone(), wy0.clone(), in_x0.clone(), in_y0.clone()),
        corner(c1.clone(), r0, fx.clone(), wy0, in_x1.clone(), in_y0),
        corner(c0, r1.clone(), wx0, fy.clone(), in_x0, in_y1.clone()),
        corner(c1, r1, fx, fy, in_x1, in_y1),
    ]
}

/// The correlations a lookup reads, computed from the features when they
/// are read rather than stored for all pixel pairs (RAFT's alternate
/// correlation): C at a bilinear sample is ⟨F₀(p), Σ wₖ Fᵢ(qₖ)⟩ / √F, the
/// same sum as the volume's lookup, so the two agree within rounding. Its
/// memory is linear in the pixels (the features, and one chunk of sampled
/// source features at a time) where the volume's grows with their square;
/// each lookup costs Z·4·F multiply-adds a pixel, against the volume's
/// h·w·F a pixel once per source.
#[derive(Clone, Debug)]
pub struct FeatureCorrelation {
    /// `[B, h·w, F]`, divided by √F.
    pub(crate) reference: Tensor<3>,
    /// `[B, h·w, F]`.
    pub(crate) source: Tensor<3>,
    pub batch: usize,
    pub height: usize,
    pub width: usize,
}

/// Sampled source features a chunk of the on-demand lookup holds at once
/// (elements): 16 Mi, 64 MiB in f32.
pub const ON_DEMAND_CHUNK_ELEMENTS: usize = 16 << 20;

/// Above this size of the sources' all-pairs volumes together (bytes,
/// f32), an inference computes correlations on demand: 1 GiB. With the
/// paper's 4 sources that is 256 MiB a source, a 1/8 grid of about 8,200
/// pixels (photos from about 820×820 up; 768×576 stays on the volumes);
/// ranking 8 candidates switches at half that grid. Counting every source
/// matters for time as well as memory: building the volumes costs
/// (pixels)² per source, where the lookups on demand cost pixels ×
/// samples per iteration that reads the source.
pub const ON_DEMAND_ABOVE_BYTES: u128 = 1 << 30;

/// Whether a forward over `batch` items with `sources` sources of
/// `height`×`width` features reads correlations on demand rather than from
/// the all-pairs volumes, as `ops` asks: by default only in inference,
/// where the volumes would be over [`ON_DEMAND_ABOVE_BYTES`] (a training
/// step's crops are small, and it stays on the paper's volume and its fast
/// backward).
pub fn reads_on_demand(ops: &Ops, batch: usize, sources: usize, height: usize, width: usize) -> bool {
    match ops.correlation_choice() {
        CorrelationChoice::AllPairs => false,
        CorrelationChoice::OnDemand => true,
        CorrelationChoice::Auto => !ops.training() && sources as u128 * volume_bytes(batch, height, width) > ON_DEMAND_ABOVE_BYTES,
    }
}

/// Bytes of one source's all-pairs volume over `batch` items of
/// `height`×`width` features, in f32.
pub fn volume_bytes(batch: usize, height: usize, width: usize) -> u128 {
    let p = height as u128 * width as u128;
    batch as u128 * p * p * 4
}

impl FeatureCorrelation {
    /// `reference`, `source`: `[B, F, h, w]` features.
    pub fn new(reference: Tensor<4>, source: Tensor<4>) -> Self {
        let [b, f, h, w] = reference.dims();
        let channels_last = |t: Tensor<4>| t.reshape([b, f, h * w]).swap_dims(1, 2);
        Self { reference: channels_last(reference).div_scalar((f as f32).sqrt()), source: channels_last(source), batch: b, height: h, width: w }
    }

    /// As [`CorrelationVolume::lookup`]: `[B, Z, h, w]`, in burn's
    /// operations (on flex the seam runs it as one loop,
    /// [`Ops::lookup`]).
    pub fn lookup(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        self.lookup_in_chunks(coords, offsets, radius, ON_DEMAND_CHUNK_ELEMENTS)
    }

    /// The lookup over pixels in chunks of at most `chunk_elements`
    /// sampled feature values (at least one pixel a chunk).
    fn lookup_in_chunks(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize, chunk_elements: usize) -> Tensor<4> {
        let (b, h, w) = (self.batch, self.height, self.width);
        let (p, f) = (h * w, self.reference.dims()[2]);
        let z = (2 * radius + 1).pow(2);
        let corners = corners(coords, offsets, radius, [b, h, w]);
        let chunk = (chunk_elements / (z * f)).clamp(1, p);
        let mut rows = Vec::with_capacity(b);
        for item in 0..b {
            let (reference, source) =
                (self.reference.clone().slice_dim(0, item..item + 1).reshape([p, f]), self.source.clone().slice_dim(0, item..item + 1).reshape([p, f]));
            let mut parts = Vec::with_capacity(p.div_ceil(chunk));
            for start in (0..p).step_by(chunk) {
                let (pixels, n) = (item * p + start..item * p + (start + chunk).min(p), (start + chunk).min(p) - start);
                let reference = reference.clone().slice_dim(0, start..start + n).reshape([n, 1, f]);
                let mut sum: Option<Tensor<2>> = None;
                for corner in &corners {
                    let index = corner.index.clone().slice_dim(0, pixels.clone()).reshape([n * z]);
                    let sampled = source.clone().select(0, index).reshape([n, z, f]);
                    let c = Part::Lookup.cast((sampled * reference.clone()).sum_dim(2).reshape([n, z])) * corner.weight.clone().slice_dim(0, pixels.clone());
                    sum = Some(match sum {
                        Some(s) => s + c,
                        None => c,
                    });
                }
                parts.push(sum.expect("four corners"));
            }
            rows.push(Tensor::cat(parts, 0));
        }
        Part::Features.cast(Tensor::cat(rows, 0)).reshape([b, h, w, z]).permute([0, 3, 1, 2])
    }
}

/// What the refinement loop reads correlations from: the paper's
/// all-pairs volume, or the features themselves ([`FeatureCorrelation`]),
/// which [`reads_on_demand`] chooses where the
/// volume would be large.
// One a source a forward, made once and then borrowed: the variants' sizes
// (a tensor handle is some hundred bytes) cost nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum Correlation {
    AllPairs(CorrelationVolume),
    OnDemand(FeatureCorrelation),
}

impl Correlation {
    /// `reference`, `source`: `[B, F, h, w]` features.
    pub fn new(reference: Tensor<4>, source: Tensor<4>, on_demand: bool) -> Self {
        if on_demand {
            Self::OnDemand(FeatureCorrelation::new(reference, source))
        } else {
            Self::AllPairs(CorrelationVolume::new(reference, source))
        }
    }

    /// `Z = (2r+1)²` bilinear samples per reference pixel, `[B, Z, h, w]`
    /// ([`CorrelationVolume::lookup`]).
    pub fn lookup(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize, ops: &Ops) -> Tensor<4> {
        match self {
            Self::AllPairs(volume) => volume.lookup(coords, offsets, radius, ops),
            Self::OnDemand(f) => {
                let grid = [f.batch, f.height, f.width];
                let from = LookupFrom::Features { reference: &f.reference, source: &f.source };
                ops.lookup(from, grid, coords, offsets, radius, |coords, offsets| f.lookup(coords, offsets, radius))
            }
        }
    }

    /// The all-pairs volume, where there is one.
    pub fn volume(&self) -> Option<&CorrelationVolume> {
        match self {
            Self::AllPairs(volume) => Some(volume),
            Self::OnDemand(_) => None,
        }
    }
}

/// The fixed (2r+1)² window: x and y displacement of sample z = side·iy + ix.
fn window(radius: usize, device: &Device) -> (Tensor<1>, Tensor<1>) {
    let side = 2 * radius + 1;
    let r = radius as f32;
    let dx: Vec<f32> = (0..side * side).map(|z| (z % side) as f32 - r).collect();
    let dy: Vec<f32> = (0..side * side).map(|z| (z / side) as f32 - r).collect();
    (
        Part::Lookup.cast(Tensor::<1>::from_data(TensorData::new(dx, [side * side]), device)),
        Part::Lookup.cast(Tensor::<1>::from_data(TensorData::new(dy, [side * side]), device)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Bool, Distribution};

    /// The on-demand lookup against the volume's gather version: samples
    /// inside, across and outside the grid, projections behind the camera
    /// (−1e4), with and without offsets, in one chunk and in chunks of 3
    /// pixels (the last one short), and on every path of the seam. Within
    /// 1e-5 per element: the same sums in another order.
    #[test]
    fn on_demand_lookup_matches_the_volume() {
        let device = Device::flex();
        let (b, f, h, w, radius) = (2, 8, 5, 7, 2usize);
        let z = (2 * radius + 1).pow(2);
        let normal = Distribution::Normal(0.0, 1.0);
        let f0 = Tensor::<4>::random([b, f, h, w], normal, &device);
        let f1 = Tensor::<4>::random([b, f, h, w], normal, &device);
        let xy = Tensor::<4>::random([b, h, w, 2], Distribution::Uniform(-3.0, 9.0), &device);
        let behind: Vec<bool> = (0..b * h * w * 2).map(|i| (i / 2) % 3 == 0).collect();
        let coords = xy.mask_fill(Tensor::<4, Bool>::from_data(TensorData::new(behind, [b, h, w, 2]), &device), -1e4);
        let offsets = Tensor::<4>::random([b, 2 * z, h, w], Distribution::Normal(0.0, 1.5), &device);
        let volume = CorrelationVolume::new(f0.clone(), f1.clone());
        let features = FeatureCorrelation::new(f0, f1);
        for off in [None, Some(offsets)] {
            let want = volume.lookup_gather(coords.clone(), off.clone(), radius);
            for chunk in [ON_DEMAND_CHUNK_ELEMENTS, 3 * z * f] {
                let got = features.lookup_in_chunks(coords.clone(), off.clone(), radius, chunk);
                assert_eq!(got.dims(), [b, z, h, w]);
                let err = (got - want.clone()).abs().max().into_scalar::<f32>();
                assert!(err < 1e-5, "chunks of {chunk}, offsets {}: differ by {err}", off.is_some());
            }
            // The seam's loop on flex (and burn's operations elsewhere).
            for ops in Ops::available(&device, burn::tensor::DType::F32) {
                let got = Correlation::OnDemand(features.clone()).lookup(coords.clone(), off.clone(), radius, &ops);
                let err = (got - want.clone()).abs().max().into_scalar::<f32>();
                assert!(err < 1e-5, "{:?}, offsets {}: differ by {err}", ops.path(), off.is_some());
            }
        }
    }

    #[test]
    fn the_volume_is_kept_below_the_threshold_in_inference_only() {
        use crate::ops::{CorrelationChoice, Ops};
        let (inference, training) = (Ops::for_device(&Device::flex()), Ops::for_device(&Device::flex().autodiff()));
        // With 4 sources: 768×576 photos (96×72 at 1/8), 182 MiB a source,
        // below; 1000×656 (125×82), 401 MiB a source, above.
        assert!(!reads_on_demand(&inference, 1, 4, 72, 96));
        assert!(reads_on_demand(&inference, 1, 4, 82, 125));
        // 800×600 (100×75, 215 MiB a source): on the volumes with 4 sources, on demand with 8.
        assert!(!reads_on_demand(&inference, 1, 4, 75, 100));
        assert!(reads_on_demand(&inference, 1, 8, 75, 100));
        assert!(!reads_on_demand(&training, 1, 4, 82, 125), "training stays on the volume");
        assert!(reads_on_demand(&training.clone().with_correlation(CorrelationChoice::OnDemand), 1, 1, 4, 4));
        assert!(!reads_on_demand(&inference.with_correlation(CorrelationChoice::AllPairs), 1, 4, 82, 125));
    }
}
