//! The seam between the paper's modules and the fast kernels of
//! `ramdepth-kernels`: the one place that looks at the device, the
//! precision and autodiff, and chooses who computes.
//!
//! A forward chooses its [`Ops`] once ([`Ops::choose`], or a caller forces
//! one with [`Ops::new`]) and hands it to every module, the way RAFT passes
//! its correlation function. The seam knows no module: an operation takes
//! tensors and burn layers, and where a kernel needs a module's weights in
//! its own terms ([`ConvWeights`], [`EncoderWeights`], [`StepWeights`]) the
//! module hands them over, computed only when that kernel runs. Where a
//! module has its own composition of burn's operations (the lookup's
//! gathers, the convex combination, the encoder's layers), it passes that
//! in too, and the seam runs it wherever no kernel takes the operation.
//!
//! The paths: burn's own operations, which every backend runs
//! ([`Path::Burn`]), and on flex in f32 the kernels: the crate's own
//! ([`Path::Flex`]) or, where oneDNN is in use, oneDNN's convolutions
//! ([`Path::FlexOnednn`]), which in inference also run the encoder and the
//! refinement step channels-last. Each path gives the same values up to
//! the order of the sums (`path_tests` and the parity tests check every
//! path).

use std::ops::Range;
use std::sync::Arc;

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::module::{batch_norm, batch_norm_train, conv2d};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Device, Slice, Tensor, TensorData};

use ramdepth_kernels::channels_last::{self, ChannelsLastStep};
use ramdepth_kernels::flex::{f32s, read_flex};
use ramdepth_kernels::{batch_norm_grad, convex_grad, elementwise, gru_grad, lookup, lookup_grad, onednn, onednn_conv, shifted_conv, shifted_conv_grad};

pub use ramdepth_kernels::channels_last::{ConvWeights, ResidualWeights, StepWeights};
pub use ramdepth_kernels::Activation;

use crate::error::ModelError;
use crate::precision::{like, precision_of, Part};

/// Which implementation of the operations a forward runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Path {
    /// burn's own operations, on any backend and precision.
    Burn,
    /// f32 on flex: the crate's own kernels (shifted-GEMM convolutions, the
    /// one-loop lookup, one-pass element-wise steps, and in training
    /// operations with their own backward).
    Flex,
    /// [`Path::Flex`] with oneDNN's convolutions, and in inference the
    /// encoder and the refinement step channels-last.
    FlexOnednn,
}

impl Path {
    pub fn name(self) -> &'static str {
        match self {
            Path::Burn => "burn",
            Path::Flex => "flex kernels",
            Path::FlexOnednn => "flex kernels + oneDNN",
        }
    }
}

/// The operations of one forward: a [`Path`], whether it trains
/// (autodiff: BatchNorm on batch statistics, the kernels' training forms)
/// and, for a replica of data-parallel training, the sync that makes its
/// BatchNorms use the whole batch's statistics ([`Ops::with_sync`]).
#[derive(Clone, Debug)]
pub struct Ops {
    path: Path,
    training: bool,
    sync: Option<Arc<dyn StatisticsSync>>,
    correlation: CorrelationChoice,
}

impl PartialEq for Ops {
    fn eq(&self, other: &Self) -> bool {
        let same_sync = match (&self.sync, &other.sync) {
            (None, None) => true,
            (Some(a), Some(b)) => Arc::ptr_eq(a, b),
            _ => false,
        };
        (self.path, self.training, self.correlation) == (other.path, other.training, other.correlation) && same_sync
    }
}

impl Eq for Ops {}

/// BatchNorm statistics gathered over the shares of data-parallel replicas
/// (`ramdepth_runtime::batch_sync` implements it): what a replica's
/// BatchNorms normalise by in training ([`Ops::with_sync`]).
pub trait StatisticsSync: Send + Sync + std::fmt::Debug {
    /// Per-channel statistics of `x` (`[B, C, H, W]`) over every replica's
    /// share.
    fn batch_statistics(&self, x: &Tensor<4>) -> BatchStatistics;
    /// This replica's rank; rank 0 keeps the running statistics.
    fn rank(&self) -> usize;
}

/// Per-channel batch statistics (`[C]`): the mean, the biased variance
/// that normalises, and the unbiased one (detached) that running
/// statistics fold in.
#[derive(Clone, Debug)]
pub struct BatchStatistics {
    pub mean: Tensor<1>,
    pub var: Tensor<1>,
    pub unbiased: Tensor<1>,
}

/// The encoder's layers in the channels-last kernels' terms, BatchNorms
/// folded in ([`Ops::encode`]).
pub struct EncoderWeights {
    pub stem: ConvWeights,
    pub blocks: Vec<ResidualWeights>,
    pub out: ConvWeights,
}

/// How the refinement loop reads correlations
/// (`crate::correlation::reads_on_demand` applies it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CorrelationChoice {
    /// The all-pairs volume, unless an inference's volume would be over
    /// `crate::correlation::ON_DEMAND_ABOVE_BYTES`.
    #[default]
    Auto,
    /// Always the paper's all-pairs volume.
    AllPairs,
    /// Always on demand (`crate::correlation::FeatureCorrelation`).
    OnDemand,
}

/// The path a forward on `device` takes, for logs and `ramdepth bench`:
/// on flex with oneDNN's status, since bf16 and f16 leave the (f32) fast
/// kernels and oneDNN for burn's own operations.
pub fn path_note(device: &Device) -> String {
    let path = Ops::for_device(device).path();
    match (path, is_flex(device)) {
        (Path::Flex | Path::FlexOnednn, _) => format!("{} ({})", path.name(), onednn::status()),
        (Path::Burn, true) => format!("{} (the fast kernels and oneDNN are f32 only)", path.name()),
        (Path::Burn, false) => path.name().to_string(),
    }
}

fn is_flex(device: &Device) -> bool {
    if device.is_autodiff() {
        device.clone().inner() == Device::flex()
    } else {
        *device == Device::flex()
    }
}

impl Ops {
    /// The fastest path for tensors of `dtype` on `device`.
    pub fn choose(device: &Device, dtype: DType) -> Self {
        let path = match (is_flex(device) && dtype == DType::F32, onednn::available()) {
            (false, _) => Path::Burn,
            (true, false) => Path::Flex,
            (true, true) => Path::FlexOnednn,
        };
        Self { path, training: device.is_autodiff(), sync: None, correlation: CorrelationChoice::Auto }
    }

    /// The fastest path for the features of a forward on `device`, in the
    /// type the precision policy gives them there ([`crate::precision`]).
    pub fn for_device(device: &Device) -> Self {
        Self::choose(device, Part::Features.dtype(precision_of(device)).into())
    }

    /// `path` on `device`, refused where it cannot run there.
    pub fn new(device: &Device, dtype: DType, path: Path) -> Result<Self, ModelError> {
        let ops = Self { path, training: device.is_autodiff(), sync: None, correlation: CorrelationChoice::Auto };
        if Self::available(device, dtype).contains(&ops) {
            return Ok(ops);
        }
        Err(ModelError::PathUnavailable { path: path.name().into(), device: format!("{device:?}"), dtype: format!("{dtype:?}") })
    }

    /// Every path that can run on `device` in `dtype`, burn's first.
    pub fn available(device: &Device, dtype: DType) -> Vec<Self> {
        let training = device.is_autodiff();
        let mut paths = vec![Path::Burn];
        if is_flex(device) && dtype == DType::F32 {
            paths.push(Path::Flex);
            if onednn::available() {
                paths.push(Path::FlexOnednn);
            }
        }
        paths.into_iter().map(|path| Self { path, training, sync: None, correlation: CorrelationChoice::Auto }).collect()
    }

    pub fn path(&self) -> Path {
        self.path
    }

    pub fn training(&self) -> bool {
        self.training
    }

    /// These operations with correlations read as `choice` says.
    pub fn with_correlation(self, choice: CorrelationChoice) -> Self {
        Self { correlation: choice, ..self }
    }

    /// How correlations are to be read.
    pub fn correlation_choice(&self) -> CorrelationChoice {
        self.correlation
    }

    /// These operations as a replica of data-parallel training: BatchNorm
    /// in training normalises by the statistics `sync` gathers over every
    /// replica's share, and only rank 0 folds them into the running
    /// statistics.
    pub fn with_sync(self, sync: Arc<dyn StatisticsSync>) -> Self {
        Self { sync: Some(sync), ..self }
    }

    /// Whether BatchNorm in training folds its statistics into the running
    /// ones: always on one device, on rank 0 only among replicas (which
    /// share them).
    pub fn keeps_running_statistics(&self) -> bool {
        self.sync.as_ref().is_none_or(|m| m.rank() == 0)
    }

    fn flex(&self) -> bool {
        self.path != Path::Burn
    }

    fn onednn(&self) -> bool {
        self.path == Path::FlexOnednn
    }

    // ---- Convolutions ----

    /// activation(conv(x)) of a layer.
    pub fn conv(&self, conv: &Conv2d, x: Tensor<4>, activation: Activation) -> Tensor<4> {
        let bias = conv.bias.as_ref().map(|b| b.val());
        self.conv_tensors(x, conv.weight.val(), bias, ConvShape::of(conv), activation)
    }

    /// A convolution followed by a per-channel affine map and `activation`
    /// (a BatchNorm and maybe a ReLU): in inference with oneDNN as one
    /// kernel with the map `folded` into the layer's weights and the
    /// activation a post-op, one pass over the output instead of three;
    /// elsewhere `composed(x)`, the module's own layers.
    pub fn conv_affine(
        &self,
        x: Tensor<4>,
        folded: impl FnOnce() -> ConvWeights,
        activation: Activation,
        composed: impl FnOnce(Tensor<4>) -> Tensor<4>,
    ) -> Tensor<4> {
        if self.onednn() && !self.training {
            let w = folded();
            if let Some(y) = onednn_conv::conv2d_activated(x.clone(), &w.weight, w.shape, &w.bias, w.stride, w.padding, [1, 1], activation) {
                return y;
            }
        }
        composed(x)
    }

    /// A convolution by weight and bias tensors on this path.
    fn conv_tensors(&self, x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, s: ConvShape, activation: Activation) -> Tensor<4> {
        let (weight, bias) = (like(weight, &x), bias.map(|b| like(b, &x)));
        if self.onednn() && s.groups == 1 {
            let y = match (&bias, self.training) {
                (Some(b), true) => onednn_conv::conv2d_training(x.clone(), weight.clone(), b.clone(), s.stride, s.padding, s.dilation, activation),
                (None, true) => None,
                (_, false) => onednn_conv::conv2d(x.clone(), weight.clone(), bias.clone(), s.stride, s.padding, s.dilation, activation),
            };
            if let Some(y) = y {
                return y;
            }
        }
        let y = if self.flex() { self.flex_conv(x, weight, bias, s) } else { conv2d(x, weight, bias, s.options()) };
        activate(y, activation)
    }

    /// The crate's own convolutions: stride 1 as shifted GEMMs, 1×1 as a
    /// matrix product (burn-flex runs a strided 1×1 through its generic
    /// im2col path, and under autodiff every convolution's backward through
    /// `conv_transpose`; the matmul's backward is two matmuls), the rest
    /// with burn's.
    fn flex_conv(&self, x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, s: ConvShape) -> Tensor<4> {
        let dims = weight.dims();
        if !self.training && shifted_conv::takes(dims, s.stride, s.dilation, s.groups) {
            return shifted_conv::conv2d_shifted(x, weight, bias, s.padding);
        }
        if let (true, Some(b)) = (self.training, &bias) {
            if shifted_conv_grad::takes(dims, s.stride, s.dilation, s.groups, s.padding) {
                return shifted_conv_grad::conv2d_shifted_autodiff(x, weight, b.clone(), s.padding);
            }
        }
        if dims[2] == 1 && dims[3] == 1 && s.padding == [(0, 0), (0, 0)] && s.groups == 1 && s.dilation == [1, 1] {
            return conv1x1_matmul(x, weight, bias, s.stride);
        }
        if self.training && needs_wide_weight_gradient(&weight, &x) {
            return conv2d_wide(x, weight, bias, s.options());
        }
        conv2d(x, weight, bias, s.options())
    }

    /// Convolutions over a channel concatenation of which the part `part`
    /// (`x_part`, e.g. the context) is the same in every iteration, split by
    /// input channels: conv(x) = conv(rest) + conv(part), the second (with
    /// the biases) computed here, once per forward. `convs` share their
    /// geometry and input; their outputs are stacked in order.
    pub fn split(&self, convs: &[&Conv2d], part: Range<usize>, x_part: Tensor<4>) -> Split {
        let (weight, bias, s) = stacked(convs);
        let (weight, bias) = (like(weight, &x_part), like(bias, &x_part));
        let cin = weight.dims()[1];
        let share = self.conv_tensors(x_part, weight.clone().slice_dim(1, part.clone()), Some(bias.clone()), s, Activation::Identity);
        let pieces: Vec<Tensor<4>> = [0..part.start, part.end..cin].into_iter().filter(|r| !r.is_empty()).map(|r| weight.clone().slice_dim(1, r)).collect();
        let rest_weight = if pieces.len() == 1 { pieces.into_iter().next().expect("one piece") } else { Tensor::cat(pieces, 1) };
        Split { rest_weight, zero_bias: bias.zeros_like(), share, shape: s }
    }

    /// activation(conv(rest ‖ part)) from the other input channels `rest`,
    /// in their order; with oneDNN the share is added and the activation
    /// applied inside its kernel.
    pub fn conv_split(&self, split: &Split, rest: Tensor<4>, activation: Activation) -> Tensor<4> {
        let (w, b, s) = (split.rest_weight.clone(), split.zero_bias.clone(), split.shape);
        if self.onednn() {
            let share = split.share.clone();
            let y = if self.training {
                onednn_conv::conv2d_plus_then_training(rest.clone(), w.clone(), b.clone(), share, s.stride, s.padding, s.dilation, activation)
            } else {
                onednn_conv::conv2d_plus_then(rest.clone(), w.clone(), b.clone(), share, s.stride, s.padding, s.dilation, activation)
            };
            if let Some(y) = y {
                return y;
            }
        }
        activate(self.conv_tensors(rest, w, Some(b), s, Activation::Identity) + split.share.clone(), activation)
    }

    // ---- Normalisation and element-wise steps ----

    /// Training: the normalised output and the batch statistics (`[C]`),
    /// over every replica's share where there are several.
    pub fn batch_norm_train(&self, x: Tensor<4>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f64) -> (Tensor<4>, BatchStatistics) {
        let [b, c, h, w] = x.dims();
        let (gamma, beta) = (like(gamma, &x), like(beta, &x));
        let n = (b * h * w) as f64;
        let unbiased = |var: &Tensor<1>| var.clone().detach().mul_scalar(n / (n - 1.0).max(1.0));
        if let Some(member) = &self.sync {
            // burn's operations: the fused kernels see one share only.
            let stats = member.batch_statistics(&x);
            let scale = gamma.div(stats.var.clone().add_scalar(epsilon).sqrt()).reshape([1, c, 1, 1]);
            let y = (x - stats.mean.clone().reshape([1, c, 1, 1])) * scale + beta.reshape([1, c, 1, 1]);
            return (y, stats);
        }
        let (output, mean, var) = if self.flex() {
            batch_norm_grad::batch_norm_train(x, gamma, beta, epsilon)
        } else {
            let out = batch_norm_train(x, gamma, beta, epsilon);
            (out.output, out.mean, out.variance)
        };
        (output, BatchStatistics { unbiased: unbiased(&var), mean, var })
    }

    /// Inference: BN(x) with the running statistics, then a ReLU if asked;
    /// on flex as one pass of the per-channel map `affine` gives (a, d),
    /// y = a·x + d.
    pub fn batch_norm_inference(&self, x: Tensor<4>, stats: InferenceStatistics, affine: impl FnOnce() -> (Vec<f32>, Vec<f32>), then_relu: bool) -> Tensor<4> {
        if self.flex() {
            let (a, d) = affine();
            return elementwise::channel_affine(x, &a, &d, then_relu);
        }
        let device = x.device();
        let mean = like(stats.mean.to_device(&device), &x);
        let var = like(stats.var.to_device(&device), &x);
        let y = batch_norm(x.clone(), like(stats.gamma, &x), like(stats.beta, &x), mean, var, stats.epsilon);
        if then_relu {
            relu(y)
        } else {
            y
        }
    }

    /// ReLU(x + y), the residual join.
    pub fn add_relu(&self, x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
        if self.flex() && !self.training {
            return elementwise::add_relu(x, y);
        }
        relu(x + y)
    }

    /// The ConvGRU's candidate input `[r·h ‖ x]` from z‖r.
    pub fn gru_reset_concat(&self, zr: Tensor<4>, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        if self.flex() && self.training {
            return gru_grad::reset_concat(zr, h, x);
        }
        let hidden = h.dims()[1];
        Tensor::cat(vec![zr.slice_dim(1, hidden..2 * hidden) * h, x], 1)
    }

    /// The ConvGRU's new state h + z·(q − h), z the first half of z‖r.
    pub fn gru_blend(&self, zr: Tensor<4>, h: Tensor<4>, q: Tensor<4>) -> Tensor<4> {
        if self.flex() && self.training {
            return gru_grad::blend(zr, h, q);
        }
        let z = zr.slice_dim(1, 0..h.dims()[1]);
        h.clone() + z * (q - h)
    }

    // ---- Lookup and upsampling ----

    /// `Z = (2r+1)²` bilinear samples per reference pixel over the
    /// `[B, h, w]` grid, of the correlations `from` holds: on flex one loop
    /// over the samples (for the on-demand correlations in inference only),
    /// elsewhere `composed`, the module's burn operations (the arithmetic is
    /// theirs: `CorrelationVolume::lookup_gather`, `FeatureCorrelation::lookup`).
    pub fn lookup(
        &self,
        from: LookupFrom<'_>,
        grid: [usize; 3],
        coords: Tensor<4>,
        offsets: Option<Tensor<4>>,
        radius: usize,
        composed: impl FnOnce(Tensor<4>, Option<Tensor<4>>) -> Tensor<4>,
    ) -> Tensor<4> {
        match (from, self.flex(), self.training) {
            (LookupFrom::Volume(volume), true, false) => lookup::lookup(volume.clone(), coords, offsets, grid, radius),
            (LookupFrom::Volume(volume), true, true) => lookup_grad::lookup_autodiff(volume.clone(), coords, offsets, grid, radius),
            (LookupFrom::Features { reference, source }, true, false) => {
                lookup::lookup_features(reference.clone(), source.clone(), coords, offsets, grid, radius)
            }
            _ => composed(coords, offsets),
        }
    }

    /// The convex combination of the 3×3 neighbours of `depth` with the
    /// softmax of `scale · mask`: the kernels on flex, else `composed(mask,
    /// depth)`.
    pub fn convex_combination(&self, mask: Tensor<4>, depth: Tensor<4>, scale: f32, composed: impl FnOnce(Tensor<4>, Tensor<4>) -> Tensor<4>) -> Tensor<4> {
        match (self.flex(), self.training) {
            (false, _) => composed(mask, depth),
            (true, false) => convex_grad::convex_combination(mask, depth, scale),
            (true, true) => convex_grad::convex_combination_autodiff(mask, depth, scale),
        }
    }

    // ---- Whole stages ----

    /// An encoder's output: with oneDNN in inference its maps stay
    /// channels-last from the stem to the output, on the `weights` the
    /// encoder hands over; elsewhere `composed(images)`, its layers.
    pub fn encode(&self, images: Tensor<4>, weights: impl FnOnce() -> EncoderWeights, composed: impl FnOnce(Tensor<4>) -> Tensor<4>) -> Tensor<4> {
        if self.onednn() && !self.training {
            if let Some(y) = encode_channels_last(&weights(), &images) {
                return y;
            }
        }
        composed(images)
    }

    /// The refinement step channels-last, in buffers kept across
    /// iterations, where it runs: oneDNN in inference (the caller says
    /// whether the step reads its window in image axes from an all-pairs
    /// volume, the only kind it takes). `None`: the paper's modules step.
    pub fn channels_last_step(&self, weights: impl FnOnce() -> StepWeights, reference_output: &Tensor<4>, hidden_dim: usize) -> Option<ChannelsLast> {
        if self.onednn() && !self.training {
            return ChannelsLast::new(weights(), reference_output, hidden_dim);
        }
        None
    }
}

/// What a lookup reads its correlations from ([`Ops::lookup`]).
pub enum LookupFrom<'a> {
    /// The all-pairs volume, `[B·h·w, h·w]`.
    Volume(&'a Tensor<2>),
    /// The `[B, h·w, F]` features, the correlations computed where read.
    Features { reference: &'a Tensor<3>, source: &'a Tensor<3> },
}

/// BatchNorm's inference state as tensors, for burn's `batch_norm`.
pub struct InferenceStatistics {
    pub gamma: Tensor<1>,
    pub beta: Tensor<1>,
    pub mean: Tensor<1>,
    pub var: Tensor<1>,
    pub epsilon: f64,
}

/// A convolution's geometry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub stride: [usize; 2],
    pub padding: [(usize, usize); 2],
    pub dilation: [usize; 2],
    pub groups: usize,
}

impl ConvShape {
    pub fn of(conv: &Conv2d) -> Self {
        Self { stride: conv.stride, padding: explicit_padding(conv), dilation: conv.dilation, groups: conv.groups }
    }

    fn options(&self) -> ConvOptions<2> {
        ConvOptions::new_with_padding(self.stride, self.padding, self.dilation, self.groups)
    }
}

/// `[(top, bottom), (left, right)]` of a layer (the model pads explicitly).
pub fn explicit_padding(conv: &Conv2d) -> [(usize, usize); 2] {
    match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => [(top, bottom), (left, right)],
        PaddingConfig2d::Valid => [(0, 0), (0, 0)],
        ref other => panic!("convolution padding {other:?}: the model uses explicit padding"),
    }
}

/// A convolution split by input channels ([`Ops::split`]): the weights
/// over the other channels, sliced once, and the part's response.
#[derive(Clone, Debug)]
pub struct Split {
    rest_weight: Tensor<4>,
    zero_bias: Tensor<1>,
    share: Tensor<4>,
    shape: ConvShape,
}

fn activate(y: Tensor<4>, activation: Activation) -> Tensor<4> {
    match activation {
        Activation::Identity => y,
        Activation::Relu => relu(y),
        Activation::Sigmoid => sigmoid(y),
        Activation::Tanh => tanh(y),
    }
}

/// The weights and biases of `convs` stacked by output channel, and their
/// shared geometry.
fn stacked(convs: &[&Conv2d]) -> (Tensor<4>, Tensor<1>, ConvShape) {
    let first = convs[0];
    let s = ConvShape::of(first);
    assert!(
        convs.iter().all(|c| c.kernel_size == first.kernel_size && ConvShape::of(c) == s && s.groups == 1),
        "stacked convolutions must share their geometry"
    );
    let bias = |c: &Conv2d| c.bias.as_ref().expect("a biased convolution").val();
    if convs.len() == 1 {
        return (first.weight.val(), bias(first), s);
    }
    (Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0), Tensor::cat(convs.iter().map(|c| bias(c)).collect(), 0), s)
}

/// A 1×1 convolution (any stride, no padding) as `[C_out, C_in] · [C_in, H·W]`.
fn conv1x1_matmul(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, [sh, sw]: [usize; 2]) -> Tensor<4> {
    let x = if sh != 1 || sw != 1 {
        let [_, _, h, w] = x.dims();
        x.slice([Slice::from(..), Slice::from(..), Slice::new(0, Some(h as isize), sh as isize), Slice::new(0, Some(w as isize), sw as isize)])
    } else {
        x
    };
    let [b, cin, h, w] = x.dims();
    let cout = weight.dims()[0];
    let out = weight.reshape([1, cout, cin]).matmul(x.reshape([b, cin, h * w]));
    let out = match bias {
        Some(bias) => out + bias.reshape([1, cout, 1]),
        None => out,
    };
    out.reshape([b, cout, h, w])
}

/// Output channels below which burn-flex computes a weight gradient by its
/// direct small-channel convolution: burn takes the weight gradient as a
/// convolution of the input (batch as channels) with the output gradient as
/// the kernel, and flex runs that directly when the batch is at most 4 and
/// the output channels at most 16. With a whole feature map as the "kernel"
/// and a 3×3 output, that loop is tens of times slower than its im2col GEMM.
const FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT: usize = 16;
const FLEX_DIRECT_WEIGHT_GRAD_MAX_BATCH: usize = 4;

fn needs_wide_weight_gradient(weight: &Tensor<4>, x: &Tensor<4>) -> bool {
    weight.is_require_grad() && weight.dims()[0] <= FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT && x.dims()[0] <= FLEX_DIRECT_WEIGHT_GRAD_MAX_BATCH
}

/// A convolution whose weight gets zero rows up to 17 output channels, the
/// extra outputs sliced off: the same values and gradients, with the
/// weight gradient on flex's GEMM path (see above).
fn conv2d_wide(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, options: ConvOptions<2>) -> Tensor<4> {
    let [cout, cin, kh, kw] = weight.dims();
    let extra = FLEX_DIRECT_WEIGHT_GRAD_MAX_OUT + 1 - cout;
    let device = weight.device();
    let weight = Tensor::cat(vec![weight, Tensor::zeros([extra, cin, kh, kw], &device)], 0);
    let bias = bias.map(|b| Tensor::cat(vec![b, Tensor::zeros([extra], &device)], 0));
    conv2d(x, weight, bias, options).slice_dim(1, 0..cout)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 values")
}

/// A layer's weights as plain f32 values in the kernels' terms, a
/// per-channel affine map (a, d) folded in where given (a BatchNorm's in
/// inference): each output channel's weights scaled by a, the shift d in
/// the bias.
pub fn conv_weights(conv: &Conv2d, affine: Option<(Vec<f32>, Vec<f32>)>) -> ConvWeights {
    let shape = conv.weight.dims();
    let mut weight = values(conv.weight.val());
    let mut bias = conv.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; shape[0]]);
    if let Some((a, d)) = affine {
        let per_out = weight.len() / a.len();
        weight.iter_mut().enumerate().for_each(|(i, v)| *v *= a[i / per_out]);
        bias.iter_mut().zip(&a).zip(&d).for_each(|((b, a), d)| *b = a * *b + d);
    }
    let s = ConvShape::of(conv);
    assert!(s.dilation == [1, 1] && s.groups == 1, "the channels-last kernels take undilated, ungrouped convolutions");
    ConvWeights { weight, shape, bias, stride: s.stride, padding: s.padding }
}

fn encode_channels_last(weights: &EncoderWeights, images: &Tensor<4>) -> Option<Tensor<4>> {
    let device = images.device();
    let dims = images.dims();
    let x = read_flex(images.clone());
    let (out, out_dims) = channels_last::encode(&weights.stem, &weights.blocks, &weights.out, f32s(&x), dims)?;
    Some(Tensor::from_data(TensorData::new(out, out_dims), &device))
}

/// [`ChannelsLastStep`] on burn tensors: the refinement step of the paper
/// (offsets, lookup, update) as one channels-last kernel
/// ([`Ops::channels_last_step`]).
pub struct ChannelsLast {
    step: ChannelsLastStep,
    grid: [usize; 3],
    hidden_dim: usize,
    device: Device,
}

impl ChannelsLast {
    fn new(weights: StepWeights, reference_output: &Tensor<4>, hidden_dim: usize) -> Option<Self> {
        let dims = reference_output.dims();
        let reference = read_flex(reference_output.clone());
        let step = ChannelsLastStep::new(weights, f32s(&reference), dims, hidden_dim)?;
        Some(Self { step, grid: [dims[0], dims[2], dims[3]], hidden_dim, device: reference_output.device() })
    }

    /// ΔD `[B, 1, h, w]` and the keyframe score `[B]` from the projection
    /// `coords` of `depth` into the source whose all-pairs volume is
    /// `volume`, the window in image axes.
    pub fn step(&mut self, volume: &Tensor<2>, coords: Tensor<4>, depth: Tensor<4>) -> (Tensor<4>, Tensor<1>) {
        let [b, h, w] = self.grid;
        let (coords, depth, volume) = (read_flex(coords), read_flex(depth), read_flex(volume.clone()));
        let (delta, scores) = self.step.step(f32s(&coords), f32s(&depth), f32s(&volume));
        (Tensor::from_data(TensorData::new(delta, [b, 1, h, w]), &self.device), Tensor::from_data(TensorData::new(scores, [b]), &self.device))
    }

    /// The hidden state `[B, hidden, h, w]`.
    pub fn hidden(&self) -> Tensor<4> {
        let [b, h, w] = self.grid;
        Tensor::from_data(TensorData::new(self.step.hidden(), [b, self.hidden_dim, h, w]), &self.device)
    }
}

#[cfg(test)]
mod tests {
    use ramdepth_kernels::onednn;

    use super::*;

    #[test]
    fn the_choice_follows_device_precision_and_autodiff() {
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        assert_eq!(Ops::choose(&ndarray, DType::F32), Ops { path: Path::Burn, training: false, sync: None, correlation: CorrelationChoice::Auto });
        assert_eq!(
            Ops::choose(&ndarray.clone().autodiff(), DType::F32),
            Ops { path: Path::Burn, training: true, sync: None, correlation: CorrelationChoice::Auto }
        );
        assert_eq!(Ops::choose(&Device::flex(), DType::BF16).path(), Path::Burn, "the kernels are f32");
        let flex = Ops::choose(&Device::flex().autodiff(), DType::F32);
        assert!(flex.training() && flex.path() != Path::Burn);
        assert_eq!(flex.path() == Path::FlexOnednn, onednn::available());
        assert!(Ops::new(&ndarray, DType::F32, Path::Flex).is_err(), "flex kernels on ndarray");
        assert!(Ops::new(&Device::flex(), DType::F32, Path::Burn).is_ok(), "burn's composition can be forced on flex");
    }
}
