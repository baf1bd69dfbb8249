//! All-pairs correlation volume and its bilinear lookup around the projected
//! pixel (docs/model.md, "Correlation volume" and iteration step 3).

use crate::precision::Part;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::ops::Ops;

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
        ops.lookup(self, coords, offsets, radius)
    }

    pub fn lookup_gather(&self, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let (b, h, w) = (self.batch, self.height, self.width);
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
        let mut out: Option<Tensor<2>> = None;
        for (c, r, wx, wy, in_x, in_y) in [
            (c0.clone(), r0.clone(), wx0.clone(), wy0.clone(), in_x0.clone(), in_y0.clone()),
            (c1.clone(), r0, fx.clone(), wy0, in_x1.clone(), in_y0),
            (c0, r1.clone(), wx0, fy.clone(), in_x0, in_y1.clone()),
            (c1, r1, fx, fy, in_x1, in_y1),
        ] {
            let index: Tensor<2, Int> = (r + c).int();
            let weight = (wx * wy).mask_fill(in_x.bool_and(in_y).bool_not(), 0.0);
            let v = Part::Lookup.cast(self.volume.clone().gather(1, index)) * weight;
            out = Some(match out {
                Some(o) => o + v,
                None => v,
            });
        }
        Part::Features.cast(out.expect("four corners")).reshape([b, h, w, z]).permute([0, 3, 1, 2])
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
