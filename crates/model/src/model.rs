//! RAMDepth: the encoders, then a recurrent refinement of a depth state that
//! starts at zero and reads matching costs from one source per iteration.

use crate::precision::Part;
use burn::module::Module;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Tensor};

use crate::config::RamDepthConfig;
use crate::correlation::{reads_on_demand, Correlation};
use crate::encoder::Encoder;
use crate::geometry::{project, source_geometries, source_geometries_host, SCALE};
use crate::offsets::OffsetHead;
use crate::ops::{ChannelsLast, Ops, Split, StepWeights};
use crate::update::{UpdateBlock, UpdateContext};
use crate::upsample::{bilinear_upsample, ConvexUpsampler};
use crate::window::{epipolar_frame, Frame, Window};

/// A reference view and its posed sources, as the network consumes them.
#[derive(Clone, Debug)]
pub struct Views {
    /// `[B, 3, H, W]`, ImageNet-normalised RGB; H and W multiples of 8.
    pub reference: Tensor<4>,
    /// `[B, N, 3, H, W]`.
    pub sources: Tensor<5>,
    /// `[B, N+1, 3, 3]` in pixels of the input resolution, reference first.
    pub intrinsics: Tensor<4>,
    /// `[B, N, 4, 4]` T_src_from_ref = E_src · E_ref⁻¹.
    pub poses: Tensor<4>,
    /// The same intrinsics and poses on the host, where the caller has
    /// them (the loader does): the forward then computes its geometry
    /// from them and reads nothing back from the device, which on a GPU
    /// would wait for the queue to drain. `None`: read from the tensors.
    pub cameras: Option<Cameras>,
}

/// Host copies of a [`Views`]' `intrinsics` and `poses`, row-major in
/// their shapes.
#[derive(Clone, Debug, PartialEq)]
pub struct Cameras {
    /// `[B, N+1, 3, 3]`.
    pub intrinsics: Vec<f32>,
    /// `[B, N, 4, 4]`.
    pub poses: Vec<f32>,
}

impl Cameras {
    /// The cameras of batch items `items` out of a batch with `sources`
    /// sources.
    pub fn items(&self, items: std::ops::Range<usize>, sources: usize) -> Self {
        let (k, p) = ((sources + 1) * 9, sources * 16);
        Self { intrinsics: self.intrinsics[items.start * k..items.end * k].to_vec(), poses: self.poses[items.start * p..items.end * p].to_vec() }
    }
}

impl Views {
    pub fn num_sources(&self) -> usize {
        self.sources.dims()[1]
    }

    /// One reference and `sources` random images of a fronto-parallel
    /// scene with sideways baselines: the shapes and cameras of a real
    /// input, for benchmarks and tests that measure the network rather than
    /// its answers.
    pub fn random(sources: usize, height: usize, width: usize, device: &Device) -> Self {
        let f = 0.8 * width as f32;
        let k = [f, 0.0, width as f32 / 2.0, 0.0, f, height as f32 / 2.0, 0.0, 0.0, 1.0];
        let poses: Vec<f32> = (0..sources)
            .flat_map(|i| {
                let b = 0.1 * (i as f32 + 1.0);
                [1.0, 0.0, 0.0, b, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.02, 0.0, 0.0, 0.0, 1.0]
            })
            .collect();
        let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
        Self {
            reference: Tensor::random([1, 3, height, width], normal, device),
            sources: Tensor::random([1, sources, 3, height, width], normal, device),
            intrinsics: Tensor::from_data(burn::tensor::TensorData::new(k.repeat(sources + 1), [1, sources + 1, 3, 3]), device),
            poses: Tensor::from_data(burn::tensor::TensorData::new(poses, [1, sources, 4, 4]), device),
            cameras: None,
        }
    }
}

/// Which iterations to upsample to full resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Upsampling {
    /// Every iteration, for the sequence loss.
    EveryIteration,
    /// Only the last one: inference never computes the others.
    LastOnly,
}

#[derive(Clone, Debug)]
pub struct Prediction {
    /// `[B, 1, H, W]` per iteration (or only the last, see [`Upsampling`]).
    pub depths: Vec<Tensor<4>>,
    /// The final 1/8-resolution depth state `[B, 1, H/8, W/8]`.
    pub depth_low: Tensor<4>,
    /// `[B, N]` keyframe score of each source (the mean of its last lookup;
    /// −∞ for a source no iteration visited). Detached.
    pub scores: Tensor<2>,
}

impl Prediction {
    /// The final full-resolution depth `[B, 1, H, W]`.
    pub fn depth(&self) -> Tensor<4> {
        self.depths.last().expect("at least one iteration").clone()
    }

    /// Sources of each batch item ordered by descending keyframe score.
    pub fn ranking(&self) -> Vec<Vec<usize>> {
        rank_sources(&self.scores)
    }
}

/// Indices of each row of `scores` `[B, N]` by descending score.
pub fn rank_sources(scores: &Tensor<2>) -> Vec<Vec<usize>> {
    let [b, n] = scores.dims();
    let values = scores.try_to_vec_as::<f32>().expect("f32 scores");
    (0..b)
        .map(|bi| {
            let row = &values[bi * n..(bi + 1) * n];
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &c| row[c].total_cmp(&row[a]));
            order
        })
        .collect()
}

/// What the encoders produce once per forward.
#[derive(Clone, Debug)]
pub struct Encoded {
    /// F₀: `[B, F, h, w]`.
    pub reference_features: Tensor<4>,
    /// Fᵢ for each source.
    pub source_features: Vec<Tensor<4>>,
    /// Raw `reference_encoder.out`, `[B, hidden + context, h, w]`.
    pub reference_output: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct RamDepth {
    pub feature_encoder: Encoder,
    pub reference_encoder: Encoder,
    /// Absent in the `deformable = false` ablation.
    pub offsets: Option<OffsetHead>,
    pub update: UpdateBlock,
    /// Absent in the `convex_upsampling = false` ablation.
    pub upsample: Option<ConvexUpsampler>,
    pub radius: usize,
    pub hidden_dim: usize,
    /// The frame of the lookup window ([`crate::window`]): not a parameter,
    /// so any checkpoint loads under either.
    #[module(skip)]
    pub window: Window,
    /// The epipolar window's along-axis spacing as a relative depth change
    /// (`None`: one pixel).
    #[module(skip)]
    pub epipolar_step: Option<f64>,
}

impl RamDepthConfig {
    /// The network on `device`, its weights in f32 at any precision
    /// ([`crate::precision`]).
    pub fn init(&self, device: &Device) -> RamDepth {
        crate::precision::master_weights(RamDepth {
            feature_encoder: Encoder::new(self, self.feature_dim, device),
            reference_encoder: Encoder::new(self, self.reference_dim(), device),
            offsets: self.deformable.then(|| OffsetHead::new(self, device)),
            update: UpdateBlock::new(self, device),
            upsample: self.convex_upsampling.then(|| ConvexUpsampler::new(self, device)),
            radius: self.radius,
            window: self.window.unwrap_or_default(),
            epipolar_step: self.epipolar_step,
            hidden_dim: self.hidden_dim,
        })
    }
}

impl RamDepth {
    /// Learnable parameters (weights and biases), without the BatchNorm
    /// running statistics that burn's `num_params` also counts.
    pub fn parameter_count(&self) -> usize {
        use burn::store::ModuleSnapshot;
        self.collect(None, None, false)
            .iter()
            .filter(|t| !t.name.ends_with("running_mean") && !t.name.ends_with("running_var"))
            .map(|t| t.shape.iter().product::<usize>())
            .sum()
    }

    /// Runs both encoders. The feature encoder sees all N+1 views as one batch,
    /// so in training its BatchNorm statistics span every view.
    pub fn encode(&self, views: &Views, ops: &Ops) -> Encoded {
        let [b, n, c, h, w] = views.sources.dims();
        let all = Part::Features.cast(Tensor::cat(vec![views.reference.clone(), views.sources.clone().reshape([b * n, c, h, w])], 0));
        let features = self.feature_encoder.encode(all, ops);
        let [_, f, fh, fw] = features.dims();
        let reference_features = features.clone().slice_dim(0, 0..b);
        let sources = features.slice_dim(0, b..b * (n + 1)).reshape([b, n, f, fh, fw]);
        let source_features = (0..n).map(|i| sources.clone().slice_dim(1, i..i + 1).reshape([b, f, fh, fw])).collect();
        Encoded { reference_features, source_features, reference_output: self.reference_encoder.encode(Part::Features.cast(views.reference.clone()), ops) }
    }

    /// Inference: `iterations` refinements, only the last one upsampled.
    pub fn infer(&self, views: &Views, iterations: usize) -> Prediction {
        self.forward(views, iterations, Upsampling::LastOnly)
    }

    /// Every BatchNorm of the network, in a fixed order (the encoders', then
    /// the offset head's).
    pub fn batch_norms(&self) -> Vec<&crate::batch_norm::BatchNorm2d> {
        let mut all = Vec::new();
        for encoder in [&self.feature_encoder, &self.reference_encoder] {
            all.push(&encoder.stem.bn);
            for block in encoder.stages.iter().flatten() {
                all.extend([&block.bn1, &block.bn2]);
                all.extend(block.downsample.as_ref().map(|d| &d.bn));
            }
        }
        all.extend(self.offsets.as_ref().map(|o| &o.conv.bn));
        all
    }

    /// The forward on the fastest operations for the views' device and
    /// its precision ([`Ops::for_device`]).
    pub fn forward(&self, views: &Views, iterations: usize, upsampling: Upsampling) -> Prediction {
        let ops = Ops::for_device(&views.reference.device());
        self.forward_with(views, iterations, upsampling, &ops)
    }

    /// The forward with the operations `ops` (e.g. burn's own,
    /// [`Ops::new`] with [`crate::ops::Path::Burn`]).
    pub fn forward_with(&self, views: &Views, iterations: usize, upsampling: Upsampling, ops: &Ops) -> Prediction {
        assert!(iterations > 0, "at least one iteration is needed");
        let n = views.num_sources();
        assert!(n > 0, "at least one source view is needed");
        let encoded = self.encode(views, ops);
        let [b, _, h, w] = encoded.reference_features.dims();
        let device = encoded.reference_features.device();
        let geometry = match &views.cameras {
            Some(c) => source_geometries_host(&c.intrinsics, &c.poses, [b, n], h, w, &device),
            None => source_geometries(&views.intrinsics, &views.poses, h, w),
        };
        // All pairs, as the paper, unless its volume would be large (photos
        // at their own size): then only what each lookup reads.
        let on_demand = reads_on_demand(ops, b, n, h, w);
        let volumes: Vec<Correlation> =
            encoded.source_features.iter().map(|fi| Correlation::new(encoded.reference_features.clone(), fi.clone(), on_demand)).collect();
        // The upsampler's response to the reference output, once.
        let upsample_reference = self.upsample.as_ref().map(|u| u.reference_response(encoded.reference_output.clone(), ops));
        // Layers compute in the run's precision; the depth state is f32 at
        // any precision (16-bit floats step by 1/8 at depth 16): `precision`.
        let mut step = self.refinement(encoded.reference_output, on_demand, ops);

        let mut depth = Part::Depth.cast(Tensor::<4>::zeros([b, 1, h, w], &device));
        let mut scores: Vec<Option<Tensor<1>>> = vec![None; n];
        let mut depths = Vec::new();
        for s in 0..iterations {
            let i = s % n;
            depth = depth.detach();
            let coords = project(depth.clone(), &geometry[i]);
            let frame = (self.window == Window::Epipolar).then(|| epipolar_frame(depth.clone(), &geometry[i], self.epipolar_step));
            let (delta, score) = step.step(&volumes[i], coords, Part::Features.cast(depth.clone()), frame.as_ref());
            scores[i] = Some(score);
            depth = depth + Part::Depth.cast(delta);
            if upsampling == Upsampling::EveryIteration || s + 1 == iterations {
                let up = match (&self.upsample, &upsample_reference) {
                    (Some(up), Some(r)) => up.forward(Part::Features.cast(depth.clone()), step.hidden(), r, ops),
                    _ => bilinear_upsample(Part::Features.cast(depth.clone())),
                };
                depths.push(Part::Depth.cast(up));
            }
        }
        Prediction { depths, depth_low: depth, scores: collect_scores(scores, b, &device) }
    }

    /// The refinement step: channels-last where the seam has it and it
    /// applies (it reads its window in image axes, from an all-pairs
    /// volume), else the paper's modules.
    fn refinement(&self, reference_output: Tensor<4>, on_demand: bool, ops: &Ops) -> Box<dyn Refine + '_> {
        if self.window == Window::Image && !on_demand {
            if let Some(step) = ops.channels_last_step(|| self.step_weights(), &reference_output, self.hidden_dim) {
                return Box::new(step);
            }
        }
        Box::new(PaperStep::new(self, reference_output, ops.clone()))
    }

    /// The refinement step's layers in the channels-last kernels' terms.
    pub fn step_weights(&self) -> StepWeights {
        self.update.step_weights(self.offsets.as_ref().map(|o| o.kernel_weights()), self.radius)
    }
}

/// One refinement step against a source, as the loop of
/// [`RamDepth::forward_with`] drives it: the paper's ([`PaperStep`]) or a
/// kernel's that computes the same ([`Ops::channels_last_step`]).
pub trait Refine {
    /// ΔD `[B, 1, h, w]` and the keyframe score `[B]` (the lookup's mean,
    /// detached) from the projection `coords` `[B, h, w, 2]` of the current
    /// `depth` into the source of `volume`, the window read in `frame`
    /// (`None`: image axes).
    fn step(&mut self, volume: &Correlation, coords: Tensor<4>, depth: Tensor<4>, frame: Option<&Frame>) -> (Tensor<4>, Tensor<1>);
    /// The hidden state `[B, hidden, h, w]`, for the upsampler.
    fn hidden(&self) -> Tensor<4>;
}

/// The paper's iteration step in the model's modules (docs/model.md, "The iteration loop", steps 2–5):
/// offsets Θ, the lookup around the projection, the update. The context's
/// share of the convolutions that read it is computed once per forward.
pub struct PaperStep<'a> {
    model: &'a RamDepth,
    ops: Ops,
    hidden: Tensor<4>,
    offsets: Option<Split>,
    update: UpdateContext,
}

impl<'a> PaperStep<'a> {
    /// hidden = tanh(first `hidden_dim` channels of the reference
    /// output), context = ReLU(the rest).
    pub fn new(model: &'a RamDepth, reference_output: Tensor<4>, ops: Ops) -> Self {
        let channels = reference_output.dims()[1];
        let hidden = tanh(reference_output.clone().slice_dim(1, 0..model.hidden_dim));
        let context = relu(reference_output.slice_dim(1, model.hidden_dim..channels));
        let offsets = model.offsets.as_ref().map(|o| o.context_share(context.clone(), &ops));
        let update = model.update.context_share(context, &ops);
        Self { model, ops, hidden, offsets, update }
    }
}

impl Refine for PaperStep<'_> {
    fn step(&mut self, volume: &Correlation, coords: Tensor<4>, depth: Tensor<4>, frame: Option<&Frame>) -> (Tensor<4>, Tensor<1>) {
        let (m, ops) = (self.model, &self.ops);
        let offsets = m.offsets.as_ref().zip(self.offsets.as_ref()).map(|(o, share)| o.forward(share, self.hidden.clone(), depth.clone(), ops));
        let offsets = match frame {
            Some(f) => Some(Part::Features.cast(f.offsets(offsets, m.radius))),
            None => offsets,
        };
        let corr = volume.lookup(coords, offsets, m.radius, ops);
        let [b, z, h, w] = corr.dims();
        let score = Part::Scores.cast(corr.clone().detach()).reshape([b, z * h * w]).mean_dim(1).reshape([b]);
        let (hidden, delta) = m.update.forward(self.hidden.clone(), &self.update, corr, depth, ops);
        self.hidden = hidden;
        (delta, score)
    }

    fn hidden(&self) -> Tensor<4> {
        self.hidden.clone()
    }
}

impl Refine for ChannelsLast {
    fn step(&mut self, volume: &Correlation, coords: Tensor<4>, depth: Tensor<4>, frame: Option<&Frame>) -> (Tensor<4>, Tensor<1>) {
        assert!(frame.is_none(), "the channels-last step reads its window in image axes only (RamDepth::refinement)");
        let volume = volume.volume().expect("the channels-last step reads an all-pairs volume (RamDepth::refinement)");
        ChannelsLast::step(self, &volume.volume, coords, depth)
    }

    fn hidden(&self) -> Tensor<4> {
        ChannelsLast::hidden(self)
    }
}

/// `[B, N]` scores, −∞ for a source no iteration visited.
fn collect_scores(scores: Vec<Option<Tensor<1>>>, b: usize, device: &Device) -> Tensor<2> {
    let scores = scores.into_iter().map(|s| s.unwrap_or_else(|| Part::Scores.cast(Tensor::<1>::full([b], f32::NEG_INFINITY, device)))).collect();
    Tensor::stack(scores, 1)
}

/// Input height and width must be multiples of the encoder stride.
pub fn check_input_size(h: usize, w: usize) -> Result<(), crate::ModelError> {
    if !h.is_multiple_of(SCALE) || !w.is_multiple_of(SCALE) || h == 0 || w == 0 {
        return Err(crate::ModelError::InputSize { width: w, height: h, multiple: SCALE });
    }
    Ok(())
}
