//! The refinement step of inference on flex with oneDNN, and the encoder,
//! their maps kept channels-last (NHWC) in buffers made once per forward.
//!
//! Why: in NCHW every convolution of an iteration reordered its input from
//! NCHW and its output back, wrote into fresh memory, and the update
//! concatenated its inputs anew; together about as much time as oneDNN's
//! kernels themselves (BENCHMARKS.md, "Kernels and profiles"). oneDNN's AVX-512
//! kernels work in NHWC, where a channel concatenation is a per-pixel
//! slot: the GRU's input `h ‖ context ‖ m ‖ D` lives in one buffer whose
//! context part is written once, whose `h` part the gate pass overwrites
//! with `r·h` for the candidate convolution and then with the new state,
//! and whose `m` and `D` parts each iteration writes. The arithmetic is the
//! model's iteration step (offsets, lookup, motion, two ConvGRUs, depth
//! head), whose weights the model hands over as [`StepWeights`]; BatchNorm
//! is folded into the offset head's convolution, the activations are
//! oneDNN post-ops.
//!
//! The context is the same in every iteration, so each convolution that
//! reads it (the two GRUs' z‖r and q, the offset head's first) is split by
//! input channels: the context's part of its response, bias included, is
//! computed once, and each iteration convolves only the rest and adds it
//! (oneDNN's sum post-op, before the activation). A third of the GRUs' and
//! half of the offset head's work per iteration. The model's tests check it
//! against its composition of burn's operations.

use std::ops::Range;

use rayon::prelude::*;

use crate::lookup::{transpose_samples, Window};
use crate::onednn::{self, Activation, Geometry, Layout};

/// Pixels per task of the per-pixel passes (tens of kB of channels each).
const PIXEL_CHUNK: usize = 64;

/// One convolution's f32 weights (a BatchNorm folded in where it had one).
#[derive(Clone, Debug)]
pub struct ConvWeights {
    pub weight: Vec<f32>,
    /// `[C_out, C_in, k_h, k_w]`.
    pub shape: [usize; 4],
    pub bias: Vec<f32>,
    pub stride: [usize; 2],
    /// `[(top, bottom), (left, right)]`.
    pub padding: [(usize, usize); 2],
}

impl ConvWeights {
    /// Several convolutions of one input as one, their outputs in order.
    pub fn stacked(parts: Vec<Self>) -> Self {
        let [_, cin, kh, kw] = parts[0].shape;
        let same = |p: &Self| p.shape[1..] == [cin, kh, kw] && p.padding == parts[0].padding && p.stride == parts[0].stride;
        assert!(parts.iter().all(same), "stacked convolutions share their geometry");
        Self {
            weight: parts.iter().flat_map(|p| p.weight.iter().copied()).collect(),
            shape: [parts.iter().map(|p| p.shape[0]).sum(), cin, kh, kw],
            bias: parts.iter().flat_map(|p| p.bias.iter().copied()).collect(),
            stride: parts[0].stride,
            padding: parts[0].padding,
        }
    }

    fn cout(&self) -> usize {
        self.shape[0]
    }

    fn geometry(&self, [b, h, w]: [usize; 3]) -> Geometry {
        Geometry { input: [b, self.shape[1], h, w], weight: self.shape, stride: self.stride, padding: self.padding, dilation: [1, 1] }
    }

    /// (the input channels `part` with the bias, the others without it).
    fn split(&self, part: Range<usize>) -> (Self, Self) {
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
            Self { weight, shape: [cout, channels, kh, kw], bias, stride: self.stride, padding: self.padding }
        };
        (with(pick(true), self.bias.clone()), with(pick(false), vec![0.0; cout]))
    }

    /// The convolution of the channels-last `x`, without activation, into a
    /// fresh channels-last map.
    fn respond(&self, x: &[f32], grid: [usize; 3]) -> Option<Vec<f32>> {
        let mut out = vec![0f32; grid.iter().product::<usize>() * self.cout()];
        self.run(x, grid, Layout::Nhwc, Activation::Identity, Layout::Nhwc, &mut out)?;
        Some(out)
    }

    /// `activation`(conv(x) + out), all channels-last.
    fn run_accumulating(&self, x: &[f32], grid: [usize; 3], activation: Activation, out: &mut [f32]) -> Option<()> {
        onednn::forward_into(&self.geometry(grid), x, Layout::Nhwc, &self.weight, &self.bias, activation, Layout::Nhwc, out, true)
    }

    /// The convolution of `x` (`[B, C_in, h, w]` in layout `input`) into
    /// `out` (in layout `output`), `activation` applied in oneDNN's kernel.
    fn run(&self, x: &[f32], grid: [usize; 3], input: Layout, activation: Activation, output: Layout, out: &mut [f32]) -> Option<()> {
        onednn::forward_into(&self.geometry(grid), x, input, &self.weight, &self.bias, activation, output, out, false)
    }

    /// Whether oneDNN plans this convolution as [`Self::run`] (or, with
    /// `accumulate`, [`Self::run_accumulating`]) would call it.
    fn plans(&self, grid: [usize; 3], input: Layout, activation: Activation, output: Layout, accumulate: bool) -> bool {
        onednn::plans_inference(&self.geometry(grid), input, activation, output, accumulate)
    }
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
    fn new(conv: ConvWeights, context: Range<usize>) -> Self {
        assert!(conv.stride == [1, 1], "the update's convolutions are stride 1");
        let (context, rest) = conv.split(context);
        Self { context, rest }
    }

    /// `activation`(rest(x) + `context_response`) into `out`.
    fn run_after(&self, x: &[f32], grid: [usize; 3], activation: Activation, context_response: &[f32], out: &mut [f32]) -> Option<()> {
        copy(out, context_response);
        self.rest.run_accumulating(x, grid, activation, out)
    }
}

/// The weights of one refinement step, as the model's modules hold them.
#[derive(Clone, Debug)]
pub struct StepWeights {
    /// The offset head: its 3×3 convolution (BatchNorm folded in) over
    /// `context ‖ hidden ‖ D`, and its 1×1 output; None without offsets.
    pub offsets: Option<[ConvWeights; 2]>,
    pub corr: [ConvWeights; 2],
    pub depth: [ConvWeights; 2],
    pub motion: ConvWeights,
    /// Per ConvGRU (horizontal, vertical): z and r stacked, and q, over
    /// `h ‖ context ‖ m ‖ D`.
    pub gru: [[ConvWeights; 2]; 2],
    pub head: [ConvWeights; 2],
    pub radius: usize,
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

/// The refinement step of inference, channels-last: the state (hidden,
/// context, the GRU input) and every map it needs, made once per forward.
pub struct ChannelsLastStep {
    offsets: Option<(SplitConv, ConvWeights, Vec<f32>)>,
    corr: [ConvWeights; 2],
    depth: [ConvWeights; 2],
    motion: ConvWeights,
    gru: [(GruWeights, GruContext); 2],
    head: [ConvWeights; 2],
    radius: usize,
    grid: [usize; 3],
    hidden_dim: usize,
    /// `[P, hidden]`.
    hidden: Vec<f32>,
    /// `[P, hidden + motion + 1]`: h ‖ m ‖ D, the GRU input without the context.
    gru_input: Vec<f32>,
    /// `[P, hidden + 1]`: hidden ‖ D, the offset head's input without the context.
    offset_input: Vec<f32>,
    maps: Maps,
}

impl ChannelsLastStep {
    /// The step for `reference_output` (the reference encoder's raw output,
    /// `[B, hidden + context, h, w]` NCHW, `dims`): hidden = tanh of its
    /// first `hidden_dim` channels, context = ReLU of the rest, and the
    /// context's share of each convolution that reads it. None where oneDNN
    /// has no kernel for one of the convolutions (every plan is made here).
    pub fn new(weights: StepWeights, reference_output: &[f32], dims: [usize; 4], hidden_dim: usize) -> Option<Self> {
        let [b, out_channels, h, w] = dims;
        let (hd, cx) = (hidden_dim, out_channels - hidden_dim);
        let (hw, grid) = (h * w, [b, h, w]);
        let pixels = b * hw;
        let motion = weights.motion.cout();
        let gru_in = hd + motion + 1;
        let z = (2 * weights.radius + 1).pow(2);
        let mut hidden = vec![0f32; pixels * hd];
        let mut context = vec![0f32; pixels * cx];
        let mut gru_input = vec![0f32; pixels * gru_in];
        for (q, ((hidden, context), gru)) in hidden.chunks_exact_mut(hd).zip(context.chunks_exact_mut(cx)).zip(gru_input.chunks_exact_mut(gru_in)).enumerate() {
            let (n, p) = (q / hw, q % hw);
            let channel = |c: usize| reference_output[(n * out_channels + c) * hw + p];
            for c in 0..hd {
                hidden[c] = channel(c).tanh();
                gru[c] = hidden[c];
            }
            for c in 0..cx {
                context[c] = channel(hd + c).max(0.0);
            }
        }
        let gru = weights.gru.map(|[zr, q]| GruWeights { zr: SplitConv::new(zr, hd..hd + cx), q: SplitConv::new(q, hd..hd + cx) });
        assert_eq!(gru[0].q.rest.shape[1], gru_in, "GRU input width");
        let [gru_h, gru_v] = gru;
        let gru = [(gru_h.context_response(&context, grid)?, gru_h), (gru_v.context_response(&context, grid)?, gru_v)].map(|(c, g)| (g, c));
        let offsets = match weights.offsets {
            Some([conv, out]) => {
                let conv = SplitConv::new(conv, 0..cx);
                let response = conv.context.respond(&context, grid)?;
                Some((conv, out, response))
            }
            None => None,
        };
        let map = |c: usize| vec![0f32; pixels * c];
        let maps = Maps {
            offset_hidden: map(offsets.as_ref().map_or(0, |o| o.0.rest.cout())),
            offsets: map(offsets.as_ref().map_or(0, |_| 2 * z)),
            corr0: map(weights.corr[0].cout()),
            corr1: map(weights.corr[1].cout()),
            depth0: map(weights.depth[0].cout()),
            depth1: map(weights.depth[1].cout()),
            motion_input: map(weights.corr[1].cout() + weights.depth[1].cout()),
            motion: map(motion),
            zr: map(2 * hd),
            q: map(hd),
            head: map(weights.head[0].cout()),
            delta: map(1),
        };
        let step = Self {
            offsets,
            corr: weights.corr,
            depth: weights.depth,
            motion: weights.motion,
            gru,
            head: weights.head,
            radius: weights.radius,
            grid,
            hidden_dim: hd,
            hidden,
            gru_input,
            offset_input: map(hd + 1),
            maps,
        };
        step.plans().then_some(step)
    }

    /// Whether oneDNN plans every convolution of [`Self::step`], as it
    /// calls them: then no step can fail half-way.
    fn plans(&self) -> bool {
        let (g, nhwc, nchw) = (self.grid, Layout::Nhwc, Layout::Nchw);
        let offsets = self
            .offsets
            .as_ref()
            .is_none_or(|(conv, out, _)| conv.rest.plans(g, nhwc, Activation::Relu, nhwc, true) && out.plans(g, nhwc, Activation::Identity, nchw, false));
        let grus = self
            .gru
            .iter()
            .all(|(gru, _)| gru.zr.rest.plans(g, nhwc, Activation::Sigmoid, nhwc, true) && gru.q.rest.plans(g, nhwc, Activation::Tanh, nhwc, true));
        offsets
            && grus
            && self.corr[0].plans(g, nchw, Activation::Relu, nhwc, false)
            && [&self.corr[1], &self.depth[0], &self.depth[1], &self.motion, &self.head[0]].iter().all(|c| c.plans(g, nhwc, Activation::Relu, nhwc, false))
            && self.head[1].plans(g, nhwc, Activation::Identity, nhwc, false)
    }

    /// One refinement against a source: `coords` `[B, h, w, 2]` the
    /// projection of the current `depth` (`[B, h, w]`) into it, `volume` its
    /// correlation volume `[B·h·w, h·w]`. Returns ΔD (`[B, h, w]`) and each
    /// image's mean lookup value (its keyframe score).
    pub fn step(&mut self, coords: &[f32], depth: &[f32], volume: &[f32]) -> (Vec<f32>, Vec<f32>) {
        self.try_step(coords, depth, volume).expect("every convolution of the step was planned in `new`")
    }

    fn try_step(&mut self, coords: &[f32], depth: &[f32], volume: &[f32]) -> Option<(Vec<f32>, Vec<f32>)> {
        let grid = self.grid;
        let [_, h, w] = grid;
        let hw = h * w;
        let hd = self.hidden_dim;
        let maps = &mut self.maps;

        // Θ(context ‖ hidden ‖ D), written NCHW for the lookup.
        let offsets = match &self.offsets {
            Some((conv, out, context_response)) => {
                set_channels(&mut self.offset_input, hd + 1, 0, &self.hidden, hd);
                set_channels(&mut self.offset_input, hd + 1, hd, depth, 1);
                conv.run_after(&self.offset_input, grid, Activation::Relu, context_response, &mut maps.offset_hidden)?;
                out.run(&maps.offset_hidden, grid, Layout::Nhwc, Activation::Identity, Layout::Nchw, &mut maps.offsets)?;
                Some(&maps.offsets[..])
            }
            None => None,
        };
        let z = (2 * self.radius + 1).pow(2);
        let corr = Window::new(grid, self.radius, coords, offsets).read(volume);
        let means = corr.chunks_exact(z * hw).map(|c| (c.iter().map(|&v| v as f64).sum::<f64>() / (z * hw) as f64) as f32).collect();

        // The motion features into the GRU input's m slot, D beside them.
        let [corr0, corr1] = &self.corr;
        corr0.run(&corr, grid, Layout::Nchw, Activation::Relu, Layout::Nhwc, &mut maps.corr0)?;
        corr1.run(&maps.corr0, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.corr1)?;
        let [depth0, depth1] = &self.depth;
        depth0.run(depth, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.depth0)?;
        depth1.run(&maps.depth0, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.depth1)?;
        let (c1, d1) = (corr1.cout(), depth1.cout());
        set_channels(&mut maps.motion_input, c1 + d1, 0, &maps.corr1, c1);
        set_channels(&mut maps.motion_input, c1 + d1, c1, &maps.depth1, d1);
        self.motion.run(&maps.motion_input, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.motion)?;
        let (motion, gru_in) = (self.motion.cout(), hd + self.motion.cout() + 1);
        set_channels(&mut self.gru_input, gru_in, hd, &maps.motion, motion);
        set_channels(&mut self.gru_input, gru_in, hd + motion, depth, 1);

        // Each GRU step leaves the new h in its input's h slot too.
        for (gru, context) in &self.gru {
            gru.run(&mut self.gru_input, gru_in, &mut self.hidden, grid, context, maps)?;
        }

        let [head0, head1] = &self.head;
        head0.run(&self.hidden, grid, Layout::Nhwc, Activation::Relu, Layout::Nhwc, &mut maps.head)?;
        head1.run(&maps.head, grid, Layout::Nhwc, Activation::Identity, Layout::Nhwc, &mut maps.delta)?;
        Some((maps.delta.clone(), means))
    }

    /// The hidden state `[B, hidden, h, w]`, NCHW (for the upsampler).
    pub fn hidden(&self) -> Vec<f32> {
        let [b, h, w] = self.grid;
        transpose_samples(&self.hidden, b, h * w, self.hidden_dim)
    }
}

/// One residual block's convolutions, BatchNorms folded in.
#[derive(Clone, Debug)]
pub struct ResidualWeights {
    pub conv1: ConvWeights,
    pub conv2: ConvWeights,
    pub downsample: Option<ConvWeights>,
}

/// The encoder (stem, residual blocks, 1×1 output) of `images` (`[B, 3, H,
/// W]` NCHW, `dims`) with its maps channels-last from the stem to the
/// output, in the layout oneDNN's kernels pick for these convolutions: the
/// reorders to and from NCHW around each convolution cost half as much
/// again as the convolution on the large early maps. Returns the output
/// NCHW and its shape; None where oneDNN has no kernel for one of them.
pub fn encode(stem: &ConvWeights, blocks: &[ResidualWeights], out: &ConvWeights, images: &[f32], dims: [usize; 4]) -> Option<(Vec<f32>, [usize; 4])> {
    let conv = |c: &ConvWeights, x: &[f32], dims: [usize; 4], input: Layout, activation: Activation, output: Layout| {
        let g = Geometry { input: dims, weight: c.shape, stride: c.stride, padding: c.padding, dilation: [1, 1] };
        let out = onednn::forward_in_layouts(&g, x, input, &c.weight, Some(&c.bias), activation, output)?;
        Some((out, g.output()))
    };
    let (mut x, mut dims) = conv(stem, images, dims, Layout::Nchw, Activation::Relu, Layout::Nhwc)?;
    for block in blocks {
        let (y, y_dims) = conv(&block.conv1, &x, dims, Layout::Nhwc, Activation::Relu, Layout::Nhwc)?;
        let (mut y, y_dims) = conv(&block.conv2, &y, y_dims, Layout::Nhwc, Activation::Relu, Layout::Nhwc)?;
        let shortcut = match &block.downsample {
            Some(d) => conv(d, &x, dims, Layout::Nhwc, Activation::Identity, Layout::Nhwc)?.0,
            None => x,
        };
        // ReLU(shortcut + y): element-wise, the same in any layout both share.
        y.par_chunks_mut(crate::flex::ELEMENTWISE_CHUNK).zip(shortcut.par_chunks(crate::flex::ELEMENTWISE_CHUNK)).for_each(|(y, s)| {
            y.iter_mut().zip(s).for_each(|(y, &s)| *y = (*y + s).max(0.0));
        });
        (x, dims) = (y, y_dims);
    }
    conv(out, &x, dims, Layout::Nhwc, Activation::Identity, Layout::Nchw)
}
