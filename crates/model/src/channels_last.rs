//! The refinement loop of inference on flex with oneDNN, its maps kept
//! channels-last (NHWC) in buffers made once per forward.
//!
//! Why: at 384×512 an iteration's convolutions take about twice what
//! oneDNN alone needs for them (BENCHMARKS.md, "Tenth session"): each one
//! reordered its input from NCHW and its output back, wrote into fresh
//! memory, and the update concatenated its inputs anew. oneDNN's AVX-512
//! kernels work in NHWC, where a channel concatenation is a per-pixel
//! slot: the GRU's input `h ‖ context ‖ m ‖ D` lives in one buffer whose
//! context part is written once, whose `h` part the gate pass overwrites
//! with `r·h` for the candidate convolution and then with the new state,
//! and whose `m` and `D` parts each iteration writes. The arithmetic is the
//! model's ([`crate::model::RamDepth::forward`], [`crate::update`]); BatchNorm
//! is folded into the offset head's convolution, the activations are
//! oneDNN post-ops.
//!
//! The context is the same in every iteration, so each convolution that
//! reads it (the two GRUs' z‖r and q, the offset head's first) is split by
//! input channels: the context's part of its response, bias included, is
//! computed once, and each iteration convolves only the rest and adds it
//! (oneDNN's sum post-op, before the activation). A third of the GRUs' and
//! half of the offset head's work per iteration. Tested against the plain
//! loop below.

use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Device, FloatDType, Tensor, TensorData};
use rayon::prelude::*;

use crate::batch_norm::BatchNorm2d;
use crate::correlation::{transpose_samples, CorrelationVolume, Window};
use crate::geometry::{project, SourceGeometry};
use crate::layers::{explicit_padding, fold_batch_norm};
use crate::model::RamDepth;
use crate::onednn::{self, Activation, Geometry, Layout};
use crate::shifted_conv::{f32s, read_flex};
use crate::update::ConvGru;

/// Pixels per task of the per-pixel passes (tens of kB of channels each).
const PIXEL_CHUNK: usize = 64;

/// Whether the loop applies: inference on flex in f32 with oneDNN.
pub(crate) fn applies(reference_output: &Tensor<4>) -> bool {
    let device = reference_output.device();
    !device.is_autodiff() && device == Device::flex() && reference_output.dtype() == DType::F32 && onednn::available()
}

/// What the loop leaves: the 1/8 depth `[B, 1, h, w]`, the hidden state
/// `[B, hidden, h, w]` (NCHW, for the upsampler) and each source's score.
pub(crate) struct Refined {
    pub depth: Tensor<4>,
    pub hidden: Tensor<4>,
    pub scores: Vec<Option<Tensor<1>>>,
}

/// `iterations` refinements of a zero depth, as the model's loop. None where
/// oneDNN has no kernel for one of the convolutions (each plan is made at
/// its first call, so that shows in the first iteration; nothing of the
/// caller's has changed by then).
pub(crate) fn refine(
    model: &RamDepth,
    reference_output: &Tensor<4>,
    volumes: &[CorrelationVolume],
    geometry: &[SourceGeometry],
    iterations: usize,
) -> Option<Refined> {
    let [b, out_channels, h, w] = reference_output.dims();
    let device = reference_output.device();
    let (hd, cx) = (model.hidden_dim, out_channels - model.hidden_dim);
    let (hw, grid) = (h * w, [b, h, w]);
    let pixels = b * hw;
    let weights = Weights::of(model);
    let motion = weights.motion.cout();
    // The inputs without the context: h ‖ m ‖ D and hidden ‖ D.
    let gru_in = hd + motion + 1;
    let offset_in = hd + 1;
    let z = (2 * model.radius + 1).pow(2);
    assert_eq!(weights.gru[0].q.rest.shape[1], gru_in, "GRU input width");

    // hidden = tanh(first half), context = ReLU(second half), channels-last;
    // h also in its slot of the GRU input.
    let reference = read_flex(reference_output.clone());
    let planes = f32s(&reference);
    let mut hidden = vec![0f32; pixels * hd];
    let mut context = vec![0f32; pixels * cx];
    let mut gru = vec![0f32; pixels * gru_in];
    for (q, ((hidden, context), gru)) in hidden.chunks_exact_mut(hd).zip(context.chunks_exact_mut(cx)).zip(gru.chunks_exact_mut(gru_in)).enumerate() {
        let (n, p) = (q / hw, q % hw);
        let channel = |c: usize| planes[(n * out_channels + c) * hw + p];
        for c in 0..hd {
            hidden[c] = channel(c).tanh();
            gru[c] = hidden[c];
        }
        for c in 0..cx {
            context[c] = channel(hd + c).max(0.0);
        }
    }
    let mut offset_input = vec![0f32; pixels * offset_in];

    // The context's share of each convolution that reads it, once.
    let gru_context = weights.gru.iter().map(|g| g.context_response(&context, grid)).collect::<Option<Vec<_>>>()?;
    let offset_context = match &weights.offsets {
        Some(o) => Some(o.conv.context.respond(&context, grid)?),
        None => None,
    };

    let mut maps = Maps::new(&weights, pixels, z);
    let mut depth = vec![0f32; pixels];
    let mut scores: Vec<Option<Tensor<1>>> = vec![None; volumes.len()];
    for s in 0..iterations {
        let i = s % volumes.len();
        let coords = read_flex(project(Tensor::from_data(TensorData::new(depth.clone(), [b, 1, h, w]), &device), &geometry[i]));

        // Θ(context ‖ hidden ‖ D), written NCHW for the lookup.
        let offsets = match (&weights.offsets, &offset_context) {
            (Some(OffsetWeights { conv, out }), Some(offset_context)) => {
                set_channels(&mut offset_input, offset_in, 0, &hidden, hd);
                set_channels(&mut offset_input, offset_in, hd, &depth, 1);
                conv.run_after(&offset_input, grid, Activation::Relu, offset_context, &mut maps.offset_hidden)?;
                out.run(&maps.offset_hidden, grid, Layout::Nhwc, Activation::Identity, Layout::Nchw, &mut maps.offsets)?;
                Some(&maps.offsets[..])
            }
            _ => None,
        };
        let volume = read_flex(volumes[i].volume.clone());
        let corr = Window::new(grid, model.radius, f32s(&coords), offsets).read(f32s(&volume));
        let means: Vec<f32> = corr.chunks_exact(z * hw).map(|c| (c.iter().map(|&v| v as f64).sum::<f64>() / (z * hw) as f64) as f32).collect();
        scores[i] = Some(Tensor::<1>::from_data(TensorData::new(means, [b]), &device));

        // The motion features into the GRU input's m slot, D beside them.
        let [corr0, corr1] = &weights.corr;
        corr0.run(&corr, grid, Layout::Nchw, Activation::Relu, Layout::Nhwc, &mut maps.corr0)?;
        corr1.run(&maps.corr0, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.corr1)?;
        let [depth0, depth1] = &weights.depth;
        depth0.run(&depth, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.depth0)?;
        depth1.run(&maps.depth0, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.depth1)?;
        let (c1, d1) = (corr1.cout(), depth1.cout());
        set_channels(&mut maps.motion_input, c1 + d1, 0, &maps.corr1, c1);
        set_channels(&mut maps.motion_input, c1 + d1, c1, &maps.depth1, d1);
        weights.motion.run(&maps.motion_input, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.motion)?;
        set_channels(&mut gru, gru_in, hd, &maps.motion, motion);
        set_channels(&mut gru, gru_in, hd + motion, &depth, 1);

        // Each GRU step leaves the new h in its input's h slot too.
        for (step, context) in weights.gru.iter().zip(&gru_context) {
            step.run(&mut gru, gru_in, &mut hidden, grid, context, &mut maps)?;
        }

        let [head0, head1] = &weights.head;
        head0.run(&hidden, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.head)?;
        head1.run(&maps.head, grid, Layout::Nhwc, Activation::Identity, Layout::Nhwc, &mut maps.delta)?;
        depth.iter_mut().zip(&maps.delta).for_each(|(d, delta)| *d += delta);
    }
    let hidden = transpose_samples(&hidden, b, hw, hd);
    Some(Refined {
        depth: Tensor::<4>::from_data(TensorData::new(depth, [b, 1, h, w]), &device).cast(FloatDType::F32),
        hidden: Tensor::from_data(TensorData::new(hidden, [b, hd, h, w]), &device),
        scores,
    })
}

/// Writes `src` (`[P, width]`) into channels `at..at + width` of `dst`
/// (`[P, channels]`), pixel by pixel.
fn set_channels(dst: &mut [f32], channels: usize, at: usize, src: &[f32], width: usize) {
    dst.par_chunks_mut(channels * PIXEL_CHUNK).zip(src.par_chunks(width * PIXEL_CHUNK)).for_each(|(dst, src)| {
        for (dst, src) in dst.chunks_exact_mut(channels).zip(src.chunks_exact(width)) {
            dst[at..at + width].copy_from_slice(src);
        }
    });
}

/// Copies `src` into `dst` (of the same length) in parallel.
fn copy(dst: &mut [f32], src: &[f32]) {
    const CHUNK: usize = 1 << 15;
    dst.par_chunks_mut(CHUNK).zip(src.par_chunks(CHUNK)).for_each(|(d, s)| d.copy_from_slice(s));
}

/// A convolution that reads the context, split by input channels: the
/// context's part (with the bias), run once per forward, and the rest
/// (without), run every iteration on top of it.
struct SplitConv {
    context: ConvWeights,
    rest: ConvWeights,
}

impl SplitConv {
    fn new(conv: ConvWeights, context: std::ops::Range<usize>) -> Self {
        let (context, rest) = conv.split(context);
        Self { context, rest }
    }

    /// `activation`(rest(x) + `context_response`) into `out`.
    fn run_after(&self, x: &[f32], grid: [usize; 3], activation: Activation, context_response: &[f32], out: &mut [f32]) -> Option<()> {
        copy(out, context_response);
        self.rest.run_accumulating(x, grid, activation, out)
    }
}

/// One stride-1 convolution's f32 weights, read once per forward.
struct ConvWeights {
    weight: Vec<f32>,
    /// `[C_out, C_in, k_h, k_w]`.
    shape: [usize; 4],
    bias: Vec<f32>,
    padding: [(usize, usize); 2],
}

impl ConvWeights {
    /// `conv`, with `bn` folded in where given.
    fn of(conv: &Conv2d, bn: Option<&BatchNorm2d>) -> Self {
        assert!(conv.stride == [1, 1] && conv.dilation == [1, 1] && conv.groups == 1, "the update's convolutions are stride 1");
        let (weight, bias) = match bn {
            Some(bn) => fold_batch_norm(conv, bn),
            None => {
                let bias = match &conv.bias {
                    Some(b) => f32s(&read_flex(b.val())).to_vec(),
                    None => vec![0.0; conv.weight.dims()[0]],
                };
                (f32s(&read_flex(conv.weight.val())).to_vec(), bias)
            }
        };
        Self { weight, shape: conv.weight.dims(), bias, padding: explicit_padding(conv) }
    }

    /// Several convolutions of one input as one, their outputs in order.
    fn stacked(convs: &[&Conv2d]) -> Self {
        let parts: Vec<Self> = convs.iter().map(|c| Self::of(c, None)).collect();
        let [_, cin, kh, kw] = parts[0].shape;
        assert!(parts.iter().all(|p| p.shape[1..] == [cin, kh, kw] && p.padding == parts[0].padding), "stacked convolutions share their geometry");
        Self {
            weight: parts.iter().flat_map(|p| p.weight.iter().copied()).collect(),
            shape: [parts.iter().map(|p| p.shape[0]).sum(), cin, kh, kw],
            bias: parts.iter().flat_map(|p| p.bias.iter().copied()).collect(),
            padding: parts[0].padding,
        }
    }

    fn cout(&self) -> usize {
        self.shape[0]
    }

    /// (the input channels `part` with the bias, the others without it).
    fn split(&self, part: std::ops::Range<usize>) -> (Self, Self) {
        let [cout, cin, kh, kw] = self.shape;
        let k = kh * kw;
        let pick = |inside: bool| -> Vec<f32> {
            let mut picked = Vec::new();
            for o in 0..cout {
                for c in (0..cin).filter(|c| part.contains(c) == inside) {
                    picked.extend_from_slice(&self.weight[(o * cin + c) * k..][..k]);
                }
            }
            picked
        };
        let with = |weight: Vec<f32>, bias: Vec<f32>| {
            let channels = weight.len() / (cout * k);
            Self { weight, shape: [cout, channels, kh, kw], bias, padding: self.padding }
        };
        (with(pick(true), self.bias.clone()), with(pick(false), vec![0.0; cout]))
    }

    /// The convolution of the channels-last `x`, without activation, into a
    /// fresh channels-last map.
    fn respond(&self, x: &[f32], [b, h, w]: [usize; 3]) -> Option<Vec<f32>> {
        let mut out = vec![0f32; b * h * w * self.cout()];
        self.run(x, [b, h, w], Layout::Nhwc, Activation::Identity, Layout::Nhwc, &mut out)?;
        Some(out)
    }

    /// `activation`(conv(x) + out), all channels-last.
    fn run_accumulating(&self, x: &[f32], [b, h, w]: [usize; 3], activation: Activation, out: &mut [f32]) -> Option<()> {
        let g = Geometry { input: [b, self.shape[1], h, w], weight: self.shape, stride: [1, 1], padding: self.padding, dilation: [1, 1] };
        onednn::forward_into(&g, x, Layout::Nhwc, &self.weight, &self.bias, activation, Layout::Nhwc, out, true)
    }

    /// The convolution of `x` (`[B, C_in, h, w]` in layout `input`) into
    /// `out` (in layout `output`), `activation` applied in oneDNN's kernel.
    fn run(&self, x: &[f32], [b, h, w]: [usize; 3], input: Layout, activation: Activation, output: Layout, out: &mut [f32]) -> Option<()> {
        let g = Geometry { input: [b, self.shape[1], h, w], weight: self.shape, stride: [1, 1], padding: self.padding, dilation: [1, 1] };
        onednn::forward_into(&g, x, input, &self.weight, &self.bias, activation, output, out, false)
    }
}

/// A ConvGRU's convolutions: z and r stacked, and q, each split into the
/// context's part and the rest (h or r·h, m, D).
struct GruWeights {
    zr: SplitConv,
    q: SplitConv,
}

/// A GRU's z‖r and q responses to the context.
struct GruContext {
    zr: Vec<f32>,
    q: Vec<f32>,
}

impl GruWeights {
    /// `context`: the context's input channels (after h).
    fn of(gru: &ConvGru, context: std::ops::Range<usize>) -> Self {
        Self {
            zr: SplitConv::new(ConvWeights::stacked(&[&gru.convz, &gru.convr]), context.clone()),
            q: SplitConv::new(ConvWeights::of(&gru.convq, None), context),
        }
    }

    fn context_response(&self, context: &[f32], grid: [usize; 3]) -> Option<GruContext> {
        Some(GruContext { zr: self.zr.context.respond(context, grid)?, q: self.q.context.respond(context, grid)? })
    }

    /// One GRU step on `input` (`[P, gru_in]`, h ‖ m ‖ D, its first `hidden`
    /// channels holding h on entry): h ← h + z·(q − h), into `hidden` and
    /// into `input`'s h slot for the next step.
    fn run(&self, input: &mut [f32], gru_in: usize, hidden: &mut [f32], grid: [usize; 3], context: &GruContext, maps: &mut Maps) -> Option<()> {
        let hd = self.q.rest.cout();
        self.zr.run_after(input, grid, Activation::Sigmoid, &context.zr, &mut maps.zr)?;
        // The h slot ← r·h, the candidate's input.
        input.par_chunks_mut(gru_in * PIXEL_CHUNK).zip(maps.zr.par_chunks(2 * hd * PIXEL_CHUNK)).zip(hidden.par_chunks(hd * PIXEL_CHUNK)).for_each(
            |((x, zr), h)| {
                for ((x, zr), h) in x.chunks_exact_mut(gru_in).zip(zr.chunks_exact(2 * hd)).zip(h.chunks_exact(hd)) {
                    for ((x, r), h) in x[..hd].iter_mut().zip(&zr[hd..]).zip(h) {
                        *x = r * h;
                    }
                }
            },
        );
        self.q.run_after(input, grid, Activation::Tanh, &context.q, &mut maps.q)?;
        input
            .par_chunks_mut(gru_in * PIXEL_CHUNK)
            .zip(hidden.par_chunks_mut(hd * PIXEL_CHUNK))
            .zip(maps.zr.par_chunks(2 * hd * PIXEL_CHUNK).zip(maps.q.par_chunks(hd * PIXEL_CHUNK)))
            .for_each(|((x, h), (zr, q))| {
                for (((x, h), zr), q) in x.chunks_exact_mut(gru_in).zip(h.chunks_exact_mut(hd)).zip(zr.chunks_exact(2 * hd)).zip(q.chunks_exact(hd)) {
                    for (((x, h), z), q) in x[..hd].iter_mut().zip(h.iter_mut()).zip(&zr[..hd]).zip(q) {
                        *h += z * (q - *h);
                        *x = *h;
                    }
                }
            });
        Some(())
    }
}

/// The offset head's convolutions, the first split at the context.
struct OffsetWeights {
    conv: SplitConv,
    out: ConvWeights,
}

/// The update's weights, read once per forward.
struct Weights {
    offsets: Option<OffsetWeights>,
    corr: [ConvWeights; 2],
    depth: [ConvWeights; 2],
    motion: ConvWeights,
    gru: [GruWeights; 2],
    head: [ConvWeights; 2],
}

impl Weights {
    fn of(model: &RamDepth) -> Self {
        let u = &model.update;
        let plain = |c: &Conv2d| ConvWeights::of(c, None);
        let (hd, cx) = (model.hidden_dim, u.gru_h.convq.weight.dims()[1] - model.hidden_dim - u.motion.weight.dims()[0] - 1);
        Self {
            // Input context ‖ hidden ‖ D.
            offsets: model.offsets.as_ref().map(|o| OffsetWeights {
                conv: SplitConv::new(ConvWeights::of(&o.conv.conv, Some(&o.conv.bn)), 0..cx),
                out: plain(&o.out),
            }),
            corr: [plain(&u.corr0), plain(&u.corr1)],
            depth: [plain(&u.depth0), plain(&u.depth1)],
            motion: plain(&u.motion),
            // Input h ‖ context ‖ m ‖ D.
            gru: [GruWeights::of(&u.gru_h, hd..hd + cx), GruWeights::of(&u.gru_v, hd..hd + cx)],
            head: [plain(&u.head0), plain(&u.head1)],
        }
    }
}

/// The per-iteration maps, `[P, C]` each, reused by every iteration.
struct Maps {
    offset_hidden: Vec<f32>,
    /// `[B, 2Z, h, w]` (NCHW, the lookup's layout).
    offsets: Vec<f32>,
    corr0: Vec<f32>,
    corr1: Vec<f32>,
    depth0: Vec<f32>,
    depth1: Vec<f32>,
    motion_input: Vec<f32>,
    motion: Vec<f32>,
    zr: Vec<f32>,
    q: Vec<f32>,
    head: Vec<f32>,
    delta: Vec<f32>,
}

impl Maps {
    fn new(w: &Weights, pixels: usize, z: usize) -> Self {
        let map = |c: usize| vec![0f32; pixels * c];
        let hd = w.gru[0].q.rest.cout();
        Self {
            offset_hidden: map(w.offsets.as_ref().map_or(0, |o| o.conv.rest.cout())),
            offsets: map(w.offsets.as_ref().map_or(0, |_| 2 * z)),
            corr0: map(w.corr[0].cout()),
            corr1: map(w.corr[1].cout()),
            depth0: map(w.depth[0].cout()),
            depth1: map(w.depth[1].cout()),
            motion_input: map(w.corr[1].cout() + w.depth[1].cout()),
            motion: map(w.motion.cout()),
            zr: map(2 * hd),
            q: map(hd),
            head: map(w.head[0].cout()),
            delta: map(1),
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::config::RamDepthConfig;
    use crate::geometry::source_geometries;
    use crate::model::Views;
    use crate::test_util::{onednn_loaded, randomise_batch_norm};

    /// Two images of three sources each, translated sideways and forwards.
    fn views(h: usize, w: usize, device: &Device) -> Views {
        let (b, n) = (2, 3);
        let k = [40.0, 0.0, w as f32 / 2.0, 0.0, 40.0, h as f32 / 2.0, 0.0, 0.0, 1.0];
        let intrinsics: Vec<f32> = (0..b * (n + 1)).flat_map(|_| k).collect();
        let poses: Vec<f32> = (0..b * n)
            .flat_map(|i| {
                let t = [0.1 * (i % n + 1) as f32, 0.02, -0.05 * (i / n) as f32];
                [1.0, 0.0, 0.0, t[0], 0.0, 1.0, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0]
            })
            .collect();
        let image = |shape: [usize; 4]| Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), device);
        Views {
            reference: image([b, 3, h, w]),
            sources: image([b, n * 3, h, w]).reshape([b, n, 3, h, w]),
            intrinsics: Tensor::from_data(TensorData::new(intrinsics, [b, n + 1, 3, 3]), device),
            poses: Tensor::from_data(TensorData::new(poses, [b, n, 4, 4]), device),
        }
    }

    fn max_scaled_error<const D: usize>(a: Tensor<D>, r: Tensor<D>) -> f32 {
        ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>()
    }

    /// The channels-last loop against the model's plain loop on burn's own
    /// operations (oneDNN suspended), for the tiny and the paper config and
    /// the fixed-grid ablation, with the offset head's BatchNorm far from its
    /// initial statistics and more iterations than sources: the final and
    /// the 1/8 depth and the scores within 1e-4 of max(1, |value|).
    #[test]
    fn channels_last_loop_matches_the_plain_one() {
        if !onednn_loaded() {
            return;
        }
        let device = Device::flex();
        let mut fixed_grid = RamDepthConfig::tiny();
        fixed_grid.deformable = false;
        for (name, cfg) in [("tiny", RamDepthConfig::tiny().with_initial_step(Some(0.5))), ("paper", RamDepthConfig::paper()), ("fixed grid", fixed_grid)] {
            let mut model = cfg.init(&device);
            if let Some(o) = &mut model.offsets {
                randomise_batch_norm(&mut o.conv.bn);
            }
            let views = views(32, 48, &device);
            let iterations = 5;

            // The loop itself runs (and is what `infer` takes).
            let encoded = model.encode(&views);
            let [_, _, h, w] = encoded.reference_features.dims();
            let geometry = source_geometries(&views.intrinsics, &views.poses, h, w);
            let volumes: Vec<CorrelationVolume> =
                encoded.source_features.iter().map(|f| CorrelationVolume::new(encoded.reference_features.clone(), f.clone())).collect();
            assert!(applies(&encoded.reference_output), "{name}");
            let refined = refine(&model, &encoded.reference_output, &volumes, &geometry, iterations).expect("oneDNN kernels");

            let fast = model.infer(&views, iterations);
            let plain = onednn::without(|| model.infer(&views, iterations));
            let low = max_scaled_error(refined.depth, plain.depth_low.clone());
            assert!(low < 1e-4, "{name}: 1/8 depth of the loop differs by {low}");
            let low = max_scaled_error(fast.depth_low.clone(), plain.depth_low.clone());
            let full = max_scaled_error(fast.depth(), plain.depth());
            let scores = max_scaled_error(fast.scores.clone(), plain.scores.clone());
            assert!(low < 1e-4 && full < 1e-4 && scores < 1e-4, "{name}: depth_low {low}, depth {full}, scores {scores}");
            assert!(plain.depth_low.abs().max().into_scalar::<f32>() > 1e-3, "{name}: the depth moved");
        }
    }
}
