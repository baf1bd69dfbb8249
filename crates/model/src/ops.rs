//! The seam between the paper's modules and the fast kernels of
//! `ramdepth-kernels`: the one place that looks at the device, the
//! precision, autodiff and the environment.
//!
//! A forward chooses its [`Ops`] once ([`Ops::choose`], or a caller forces
//! one with [`Ops::new`]) and hands it to every module, the way RAFT passes
//! its correlation function. Each operation below has burn's own
//! composition, which every backend runs ([`Path::Burn`]), and on flex in
//! f32 the kernels: the crate's own ([`Path::Flex`]) or, where oneDNN is
//! installed, oneDNN's convolutions ([`Path::FlexOnednn`]), which in
//! inference also run the encoder and the refinement step channels-last.
//! Each path gives the same values up to the order of the sums (the tests
//! of this module and the parity tests check every path).

use std::ops::Range;
use std::sync::OnceLock;

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::module::{batch_norm, batch_norm_train, conv2d};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Device, Slice, Tensor, TensorData};

use ramdepth_kernels::channels_last::{self, ChannelsLastStep, ConvWeights, ResidualWeights, StepWeights};
use ramdepth_kernels::flex::{f32s, read_flex};
use ramdepth_kernels::{batch_norm_grad, convex_grad, elementwise, gru_grad, lookup, lookup_grad, onednn, onednn_conv, shifted_conv, shifted_conv_grad};

pub use ramdepth_kernels::Activation;

use crate::batch_norm::BatchNorm2d;
use crate::batch_sync::{BatchStatistics, SyncMember};
use crate::correlation::{Correlation, CorrelationVolume, FeatureCorrelation};
use crate::encoder::Encoder;
use crate::error::ModelError;
use crate::model::{PaperStep, RamDepth, Refine};
use crate::precision::{like, precision_of, Part};
use crate::upsample::convex_combination_composed;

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
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Ops {
    path: Path,
    training: bool,
    sync: Option<SyncMember>,
    correlation: CorrelationChoice,
}

/// How the refinement loop reads correlations ([`Ops::on_demand_correlation`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CorrelationChoice {
    /// The all-pairs volume, unless an inference's volume would be over
    /// [`crate::correlation::ON_DEMAND_ABOVE_BYTES`].
    #[default]
    Auto,
    /// Always the paper's all-pairs volume.
    AllPairs,
    /// Always on demand ([`crate::correlation::FeatureCorrelation`]).
    OnDemand,
}

/// Whether the model uses oneDNN: installed, and not turned off with
/// `RAMDEPTH_ONEDNN=0` (or `off`). Read once.
pub fn onednn_enabled() -> bool {
    static ENABLED: OnceLock<bool> = OnceLock::new();
    *ENABLED.get_or_init(|| {
        let off = std::env::var("RAMDEPTH_ONEDNN").is_ok_and(|v| v == "0" || v.eq_ignore_ascii_case("off"));
        !off && onednn::available()
    })
}

/// What the CPU convolutions run on, for logs and `ramdepth bench`.
pub fn onednn_status() -> String {
    if std::env::var("RAMDEPTH_ONEDNN").is_ok_and(|v| v == "0" || v.eq_ignore_ascii_case("off")) {
        return "oneDNN disabled (RAMDEPTH_ONEDNN=0)".into();
    }
    onednn::status()
}

/// The path a forward on `device` takes, for logs and `ramdepth bench`:
/// on flex with oneDNN's status, since bf16 and f16 leave the (f32) fast
/// kernels and oneDNN for burn's own operations.
pub fn path_note(device: &Device) -> String {
    let path = Ops::for_device(device).path();
    match (path, is_flex(device)) {
        (Path::Flex | Path::FlexOnednn, _) => format!("{} ({})", path.name(), onednn_status()),
        (Path::Burn, true) => format!("{} (the fast kernels and oneDNN are f32 only)", path.name()),
        (Path::Burn, false) => path.name().to_string(),
    }
}

/// Whether a run requires oneDNN (`RAMDEPTH_REQUIRE_ONEDNN=1`, which
/// `.ci/run` sets after installing it): its tests then fail instead of
/// being skipped where the library does not load.
pub fn onednn_required() -> bool {
    std::env::var("RAMDEPTH_REQUIRE_ONEDNN").is_ok_and(|v| v == "1")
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
        let path = match (is_flex(device) && dtype == DType::F32, onednn_enabled()) {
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
            if onednn_enabled() {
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

    /// Whether a forward over `batch` items of `height`×`width` features
    /// computes correlations on demand rather than as the all-pairs volume.
    /// Automatically only in inference: a training step's crops are small,
    /// and it stays on the paper's volume and its fast backward.
    pub fn on_demand_correlation(&self, batch: usize, height: usize, width: usize) -> bool {
        match self.correlation {
            CorrelationChoice::AllPairs => false,
            CorrelationChoice::OnDemand => true,
            CorrelationChoice::Auto => !self.training && crate::correlation::volume_bytes(batch, height, width) > crate::correlation::ON_DEMAND_ABOVE_BYTES,
        }
    }

    /// These operations as replica `member` of data-parallel training:
    /// BatchNorm in training normalises by the statistics of every
    /// replica's share ([`crate::batch_sync`]), and only rank 0 folds them
    /// into the running statistics.
    pub fn with_sync(self, member: SyncMember) -> Self {
        Self { sync: Some(member), ..self }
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

    /// BN(conv(x)), then a ReLU if `then_relu`. In inference with oneDNN
    /// the BatchNorm is folded into the convolution and the ReLU is a
    /// post-op of its kernel: one pass over the output instead of three.
    pub fn conv_bn(&self, conv: &Conv2d, bn: &BatchNorm2d, then_relu: bool, x: Tensor<4>) -> Tensor<4> {
        if self.onednn() && !self.training {
            let folded = fold_batch_norm(conv, Some(bn));
            let s = ConvShape::of(conv);
            let activation = if then_relu { Activation::Relu } else { Activation::Identity };
            if let Some(y) = onednn_conv::conv2d_activated(x.clone(), &folded.weight, folded.shape, &folded.bias, s.stride, s.padding, s.dilation, activation) {
                return y;
            }
        }
        bn.forward(self.conv(conv, x, Activation::Identity), then_relu, self)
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

    /// Inference: BN(x) with the running statistics, then a ReLU if asked.
    pub fn batch_norm_inference(&self, bn: &BatchNorm2d, x: Tensor<4>, then_relu: bool) -> Tensor<4> {
        if self.flex() {
            let (a, d) = bn.inference_affine();
            return elementwise::channel_affine(x, &a, &d, then_relu);
        }
        let device = x.device();
        let mean = like(bn.running_mean.value_sync().to_device(&device), &x);
        let var = like(bn.running_var.value_sync().to_device(&device), &x);
        let y = batch_norm(x.clone(), like(bn.weight.val(), &x), like(bn.bias.val(), &x), mean, var, bn.epsilon);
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

    /// `Z = (2r+1)²` bilinear samples of `volume` per reference pixel
    /// ([`CorrelationVolume::lookup_gather`] for the arithmetic).
    pub fn lookup(&self, volume: &CorrelationVolume, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        let grid = [volume.batch, volume.height, volume.width];
        match (self.flex(), self.training) {
            (false, _) => volume.lookup_gather(coords, offsets, radius),
            (true, false) => lookup::lookup(volume.volume.clone(), coords, offsets, grid, radius),
            (true, true) => lookup_grad::lookup_autodiff(volume.volume.clone(), coords, offsets, grid, radius),
        }
    }

    /// The lookup of correlations computed from the features
    /// ([`crate::correlation::FeatureCorrelation`]): one loop over the
    /// samples for f32 inference on flex, else burn's operations.
    pub fn lookup_features(&self, features: &FeatureCorrelation, coords: Tensor<4>, offsets: Option<Tensor<4>>, radius: usize) -> Tensor<4> {
        match (self.flex(), self.training) {
            (true, false) => {
                let grid = [features.batch, features.height, features.width];
                lookup::lookup_features(features.reference.clone(), features.source.clone(), coords, offsets, grid, radius)
            }
            _ => features.lookup(coords, offsets, radius),
        }
    }

    /// The convex combination of the 3×3 neighbours of `depth` with the
    /// softmax of `scale · mask`.
    pub fn convex_combination(&self, mask: Tensor<4>, depth: Tensor<4>, scale: f32) -> Tensor<4> {
        match (self.flex(), self.training) {
            (false, _) => convex_combination_composed(mask.mul_scalar(scale), depth),
            (true, false) => convex_grad::convex_combination(mask, depth, scale),
            (true, true) => convex_grad::convex_combination_autodiff(mask, depth, scale),
        }
    }

    // ---- Whole stages ----

    /// The encoder's output; with oneDNN in inference its maps stay
    /// channels-last from the stem to the output.
    pub fn encode(&self, encoder: &Encoder, images: Tensor<4>) -> Tensor<4> {
        if self.onednn() && !self.training {
            if let Some(y) = encode_channels_last(encoder, &images) {
                return y;
            }
        }
        encoder.forward(images, self)
    }

    /// The refinement step the model's loop drives; with oneDNN in
    /// inference, channels-last in buffers kept across iterations.
    /// The refinement step: channels-last where it can run (oneDNN, inference,
    /// image-axes window, an all-pairs volume), else the paper's modules.
    pub fn refinement<'a>(&self, model: &'a RamDepth, reference_output: Tensor<4>, on_demand: bool) -> Box<dyn Refine + 'a> {
        // The channels-last step reads its window in image axes only, from a volume.
        if self.onednn() && !self.training && model.window == crate::window::Window::Image && !on_demand {
            if let Some(step) = ChannelsLast::new(model, &reference_output) {
                return Box::new(step);
            }
        }
        Box::new(PaperStep::new(model, reference_output, self.clone()))
    }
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

/// A layer's weights as plain f32 values, `bn` folded in where given: each
/// output channel's weights scaled by γ/√(var + ε), the shift in the bias.
fn fold_batch_norm(conv: &Conv2d, bn: Option<&BatchNorm2d>) -> ConvWeights {
    let shape = conv.weight.dims();
    let mut weight = values(conv.weight.val());
    let mut bias = conv.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; shape[0]]);
    if let Some(bn) = bn {
        let (a, d) = bn.inference_affine();
        let per_out = weight.len() / a.len();
        weight.iter_mut().enumerate().for_each(|(i, v)| *v *= a[i / per_out]);
        bias.iter_mut().zip(&a).zip(&d).for_each(|((b, a), d)| *b = a * *b + d);
    }
    let s = ConvShape::of(conv);
    assert!(s.dilation == [1, 1] && s.groups == 1, "the channels-last kernels take undilated, ungrouped convolutions");
    ConvWeights { weight, shape, bias, stride: s.stride, padding: s.padding }
}

fn encode_channels_last(encoder: &Encoder, images: &Tensor<4>) -> Option<Tensor<4>> {
    let blocks: Vec<ResidualWeights> = encoder
        .stages
        .iter()
        .flatten()
        .map(|b| ResidualWeights {
            conv1: fold_batch_norm(&b.conv1, Some(&b.bn1)),
            conv2: fold_batch_norm(&b.conv2, Some(&b.bn2)),
            downsample: b.downsample.as_ref().map(|d| fold_batch_norm(&d.conv, Some(&d.bn))),
        })
        .collect();
    let stem = fold_batch_norm(&encoder.stem.conv, Some(&encoder.stem.bn));
    let device = images.device();
    let dims = images.dims();
    let x = read_flex(images.clone());
    let (out, out_dims) = channels_last::encode(&stem, &blocks, &fold_batch_norm(&encoder.out, None), f32s(&x), dims)?;
    Some(Tensor::from_data(TensorData::new(out, out_dims), &device))
}

/// [`ChannelsLastStep`] as the model's refinement step.
struct ChannelsLast {
    step: ChannelsLastStep,
    grid: [usize; 3],
    hidden_dim: usize,
    device: Device,
}

impl ChannelsLast {
    fn new(model: &RamDepth, reference_output: &Tensor<4>) -> Option<Self> {
        let u = &model.update;
        let plain = |c: &Conv2d| fold_batch_norm(c, None);
        let gru = |g: &crate::update::ConvGru| [ConvWeights::stacked(vec![plain(&g.convz), plain(&g.convr)]), plain(&g.convq)];
        let weights = StepWeights {
            offsets: model.offsets.as_ref().map(|o| [fold_batch_norm(&o.conv.conv, Some(&o.conv.bn)), plain(&o.out)]),
            corr: [plain(&u.corr0), plain(&u.corr1)],
            depth: [plain(&u.depth0), plain(&u.depth1)],
            motion: plain(&u.motion),
            gru: [gru(&u.gru_h), gru(&u.gru_v)],
            head: [plain(&u.head0), plain(&u.head1)],
            radius: model.radius,
        };
        let dims = reference_output.dims();
        let reference = read_flex(reference_output.clone());
        let step = ChannelsLastStep::new(weights, f32s(&reference), dims, model.hidden_dim)?;
        Some(Self { step, grid: [dims[0], dims[2], dims[3]], hidden_dim: model.hidden_dim, device: reference_output.device() })
    }
}

impl Refine for ChannelsLast {
    fn step(&mut self, volume: &Correlation, coords: Tensor<4>, depth: Tensor<4>, frame: Option<&crate::window::Frame>) -> (Tensor<4>, Tensor<1>) {
        assert!(frame.is_none(), "the channels-last step reads its window in image axes only (Ops::refinement)");
        let volume = volume.volume().expect("the channels-last step reads an all-pairs volume (Ops::refinement)");
        let [b, h, w] = self.grid;
        let (coords, depth, volume) = (read_flex(coords), read_flex(depth), read_flex(volume.volume.clone()));
        let (delta, scores) = self.step.step(f32s(&coords), f32s(&depth), f32s(&volume));
        (Tensor::from_data(TensorData::new(delta, [b, 1, h, w]), &self.device), Tensor::from_data(TensorData::new(scores, [b]), &self.device))
    }

    fn hidden(&self) -> Tensor<4> {
        let [b, h, w] = self.grid;
        Tensor::from_data(TensorData::new(self.step.hidden(), [b, self.hidden_dim, h, w]), &self.device)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{Bool, Distribution, Gradients};

    use super::*;
    use crate::config::RamDepthConfig;
    use crate::model::{Upsampling, Views};
    use crate::test_util::{onednn_loaded, randomise_batch_norm, relative_l2};

    fn max_scaled_error<const D: usize>(a: Tensor<D>, r: Tensor<D>) -> f32 {
        ((a - r.clone()).abs() / r.abs().clamp_min(1.0)).max().into_scalar::<f32>()
    }

    /// The paths besides burn's that run on `device` (and a note where
    /// oneDNN is missing and not required).
    fn fast_paths(device: &Device) -> Vec<Ops> {
        onednn_loaded();
        Ops::available(device, DType::F32).into_iter().filter(|o| o.path() != Path::Burn).collect()
    }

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
        assert_eq!(flex.path() == Path::FlexOnednn, onednn_enabled());
        assert!(Ops::new(&ndarray, DType::F32, Path::Flex).is_err(), "flex kernels on ndarray");
        assert!(Ops::new(&Device::flex(), DType::F32, Path::Burn).is_ok(), "burn's composition can be forced on flex");
    }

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

    /// A model whose BatchNorms hold running statistics far from their
    /// initial ones, so that a folding or normalisation bug shows.
    fn model(cfg: &RamDepthConfig, device: &Device) -> RamDepth {
        let mut model = cfg.init(device);
        for encoder in [&mut model.feature_encoder, &mut model.reference_encoder] {
            randomise_batch_norm(&mut encoder.stem.bn);
            for block in encoder.stages.iter_mut().flatten() {
                randomise_batch_norm(&mut block.bn1);
                randomise_batch_norm(&mut block.bn2);
                if let Some(d) = &mut block.downsample {
                    randomise_batch_norm(&mut d.bn);
                }
            }
        }
        if let Some(o) = &mut model.offsets {
            randomise_batch_norm(&mut o.conv.bn);
        }
        model
    }

    fn configs() -> Vec<(&'static str, RamDepthConfig)> {
        let mut fixed_grid = RamDepthConfig::tiny();
        fixed_grid.deformable = false;
        let mut bilinear = RamDepthConfig::tiny();
        bilinear.convex_upsampling = false;
        let epipolar = RamDepthConfig::tiny().with_initial_step(Some(0.5)).with_window(Some(crate::window::Window::Epipolar));
        let epipolar_fixed_grid = fixed_grid.clone().with_window(Some(crate::window::Window::Epipolar)).with_epipolar_step(Some(0.1));
        vec![
            ("tiny", RamDepthConfig::tiny().with_initial_step(Some(0.5))),
            ("paper", RamDepthConfig::paper()),
            ("fixed grid", fixed_grid),
            ("bilinear upsampling", bilinear),
            ("epipolar window", epipolar.with_epipolar_step(Some(0.1))),
            ("epipolar window, one-pixel steps, fixed grid", epipolar_fixed_grid.with_epipolar_step(None)),
        ]
    }

    /// Inference on every path against burn's composition on flex, for the
    /// tiny and the paper config and two ablations, more iterations than
    /// sources, a batch of two: every iteration's depth, the 1/8 depth and
    /// the keyframe scores within 1e-4 of max(1, |value|); the upsampling of
    /// the last iteration only gives the same.
    #[test]
    fn every_path_equals_burn_in_inference() {
        let device = Device::flex();
        let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
        for (name, cfg) in configs() {
            let model = model(&cfg, &device);
            let views = views(32, 48, &device);
            let reference = model.forward_with(&views, 5, Upsampling::EveryIteration, &burn);
            assert!(reference.depth_low.clone().abs().max().into_scalar::<f32>() > 1e-3, "{name}: the depth moved");
            for ops in fast_paths(&device) {
                let what = format!("{name} on {}", ops.path().name());
                let every = model.forward_with(&views, 5, Upsampling::EveryIteration, &ops);
                for (s, (d, r)) in every.depths.iter().zip(&reference.depths).enumerate() {
                    let err = max_scaled_error(d.clone(), r.clone());
                    assert!(err < 1e-4, "{what}: depth of iteration {s} differs by {err}");
                }
                let low = max_scaled_error(every.depth_low.clone(), reference.depth_low.clone());
                let scores = max_scaled_error(every.scores.clone(), reference.scores.clone());
                assert!(low < 1e-4 && scores < 1e-4, "{what}: 1/8 depth {low}, scores {scores}");
                let last = model.forward_with(&views, 5, Upsampling::LastOnly, &ops);
                let err = max_scaled_error(last.depth(), reference.depth()) + max_scaled_error(last.scores, reference.scores.clone());
                assert!(err < 2e-4, "{what}: last-only inference differs by {err}");
            }
        }
    }

    struct Grads<'a>(&'a Gradients, Vec<String>, BTreeMap<String, Tensor<1>>);

    impl ModuleVisitor for Grads<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.1.push(name.into());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.1.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.0) {
                let n: usize = g.dims().iter().product();
                self.2.insert(self.1.join("."), g.reshape([n]));
            }
        }
    }

    fn gradients(model: &RamDepth, grads: &Gradients) -> BTreeMap<String, Tensor<1>> {
        let mut visitor = Grads(grads, Vec::new(), BTreeMap::new());
        model.visit(&mut visitor);
        visitor.2
    }

    /// Training on every path against burn's composition on flex with
    /// autodiff (the tiny config and the two ablations, batch statistics,
    /// three iterations over three sources, every iteration upsampled): the
    /// L1 loss of all iterations within 1e-5 relative, and the gradient of
    /// every parameter within 1e-4 relative L2 (each operation alone is
    /// within 1e-5; these are sums through the whole network). A bias
    /// followed by a BatchNorm has a zero gradient up to rounding, so each
    /// error is relative to the larger of the parameter's gradient norm and
    /// 1e-3 of the whole gradient's.
    #[test]
    fn every_path_equals_burn_in_training() {
        let device = Device::flex().autodiff();
        let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
        for (name, cfg) in configs().into_iter().filter(|(n, _)| *n != "paper") {
            // The gradient is not continuous where a ReLU's input or a lookup
            // position lies within rounding of a kink (zero, a cell edge):
            // two summation orders can fall on either side, and the early
            // layers' gradients then differ by up to ~1e-4 of the total
            // (in about one draw of twenty per config here). A wrong kernel
            // differs on every draw, so each config gets three draws and
            // must agree on one of them.
            let mut failures = Vec::new();
            for _ in 0..3 {
                match training_paths_agree(name, &cfg, &burn, &device) {
                    Ok(()) => break,
                    Err(e) => failures.push(e),
                }
            }
            assert!(failures.len() < 3, "{name}: no draw agrees:\n{}", failures.join("\n"));
        }
    }

    /// One draw of [`every_path_equals_burn_in_training`]: model, views,
    /// target; the loss within 1e-5 and each parameter's gradient within
    /// 1e-4 relative L2 (against the larger of its norm and 1e-3 of the
    /// whole gradient's) on every fast path.
    fn training_paths_agree(name: &str, cfg: &RamDepthConfig, burn: &Ops, device: &Device) -> Result<(), String> {
        let model = model(cfg, device);
        let views = views(32, 48, device);
        let target = Tensor::<4>::random([2, 1, 32, 48], Distribution::Uniform(0.5, 2.0), device);
        let loss = |ops: &Ops| {
            let p = model.forward_with(&views, 3, Upsampling::EveryIteration, ops);
            p.depths.into_iter().map(|d| (d - target.clone()).abs().mean()).reduce(|a, b| a + b).unwrap()
        };
        let reference = loss(burn);
        let reference_value = reference.clone().into_scalar::<f32>();
        let reference_grads = gradients(&model, &reference.backward());
        assert!(reference_grads.len() > 20, "{name}: gradients of every layer");
        for ops in fast_paths(device) {
            let what = format!("{name} on {}", ops.path().name());
            let ours = loss(&ops);
            let value = ours.clone().into_scalar::<f32>();
            assert!((value - reference_value).abs() <= 1e-5 * reference_value.abs(), "{what}: loss {value} against {reference_value}");
            let grads = gradients(&model, &ours.backward());
            assert_eq!(grads.len(), reference_grads.len(), "{what}: the same parameters get gradients");
            let norm = |t: &Tensor<1>| t.clone().powf_scalar(2.0).sum().sqrt().into_scalar::<f32>();
            let total = reference_grads.values().map(|g| norm(g).powi(2)).sum::<f32>().sqrt();
            for (key, r) in &reference_grads {
                let err = norm(&(grads[key].clone() - r.clone())) / norm(r).max(1e-3 * total);
                if err >= 1e-4 {
                    return Err(format!("{what}: gradient of {key} off by {err} (relative L2)"));
                }
            }
        }
        Ok(())
    }

    /// The lookup on every path against burn's gather version, through the
    /// volume's matmul: samples inside, across and outside the grid edges,
    /// projections behind the camera (−1e4), with and without offsets. The
    /// output within 1e-5 per element; under autodiff the gradients of both
    /// feature maps, the coordinates and the offsets within 1e-5 relative L2.
    #[test]
    fn lookup_paths_match_the_gather_version_with_gradients() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let training = device.is_autodiff();
            let (b, f, h, w, radius) = (2, 8, 5, 7, 2);
            let z = (2 * radius + 1) * (2 * radius + 1);
            let normal = Distribution::Normal(0.0, 1.0);
            let leaf = |t: Tensor<4>| if training { t.require_grad() } else { t };
            let f0 = leaf(Tensor::<4>::random([b, f, h, w], normal, &device));
            let f1 = leaf(Tensor::<4>::random([b, f, h, w], normal, &device));
            let xy = Tensor::<4>::random([b, h, w, 2], Distribution::Uniform(-3.0, 9.0), &device);
            let behind: Vec<bool> = (0..b * h * w * 2).map(|i| (i / 2) % 3 == 0).collect();
            let mask = Tensor::<4, Bool>::from_data(TensorData::new(behind, [b, h, w, 2]), &device);
            let coords = leaf(xy.mask_fill(mask, -1e4).detach());
            let offsets = leaf(Tensor::<4>::random([b, 2 * z, h, w], Distribution::Normal(0.0, 1.5), &device));
            let g = Tensor::<4>::random([b, z, h, w], normal, &device);
            for ops in fast_paths(&device) {
                for with_offsets in [false, true] {
                    // One graph each: burn's backward consumes the graph it runs.
                    let volume = || CorrelationVolume::new(f0.clone(), f1.clone());
                    let off = with_offsets.then(|| offsets.clone());
                    let ours = ops.lookup(&volume(), coords.clone(), off.clone(), radius);
                    let gather = volume().lookup_gather(coords.clone(), off, radius);
                    let err = (ours.clone() - gather.clone()).abs().max().into_scalar::<f32>();
                    assert!(err < 1e-5, "{:?}: lookups differ by {err}", ops.path());
                    if !training {
                        continue;
                    }
                    let (go, gg) = ((ours * g.clone()).sum().backward(), (gather * g.clone()).sum().backward());
                    let grad = |t: &Tensor<4>, grads| t.grad(grads).expect("a gradient");
                    let mut pairs = vec![("reference features", &f0), ("source features", &f1), ("coordinates", &coords)];
                    if with_offsets {
                        pairs.push(("offsets", &offsets));
                    }
                    for (what, t) in pairs {
                        let e = relative_l2(grad(t, &go), grad(t, &gg));
                        assert!(e < 1e-5, "{what} (offsets: {with_offsets}): gradients differ by {e} (relative L2)");
                    }
                }
            }
        }
    }

    /// The convex combination on every path against burn's composition,
    /// with logits spread over ±10 and depths of both signs: within 1e-5 of
    /// max(1, |v|), and under autodiff the gradients of the mask and the
    /// depth within 1e-5 relative L2.
    #[test]
    fn convex_paths_match_the_composition_with_gradients() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let leaf = |shape: [usize; 4], std: f64| {
                let t = Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device);
                if device.is_autodiff() {
                    t.require_grad()
                } else {
                    t
                }
            };
            let (mask, depth) = (leaf([2, 9 * 64, 5, 7], 10.0), leaf([2, 1, 5, 7], 2.0));
            let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
            for ops in fast_paths(&device) {
                let ours = ops.convex_combination(mask.clone(), depth.clone(), 0.25);
                let composed = burn.convex_combination(mask.clone(), depth.clone(), 0.25);
                assert_eq!(ours.dims(), [2, 1, 40, 56]);
                let err = max_scaled_error(ours.clone(), composed.clone());
                assert!(err < 1e-5, "{:?}: the combinations differ by {err}", ops.path());
                if device.is_autodiff() {
                    let g = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
                    let (go, gc) = ((ours * g.clone()).sum().backward(), (composed * g).sum().backward());
                    for (what, t) in [("mask", &mask), ("depth", &depth)] {
                        let err = relative_l2(t.grad(&go).expect("a gradient"), t.grad(&gc).expect("a gradient"));
                        assert!(err < 1e-5, "gradient of the {what} differs by {err}");
                    }
                }
            }
        }
    }

    /// Convolutions of the model's shapes (strided, 1×1, 7×7, 1-D, few and
    /// many channels) and each activation on every path against burn's:
    /// within 1e-4 of max(1, |v|); under autodiff the input's and the
    /// weight's gradients within 1e-5 relative L2. Then the split by input
    /// channels against the convolution of the concatenation.
    #[test]
    fn convolutions_on_every_path_match_burn() {
        let shapes: [(usize, usize, [usize; 2], usize); 6] =
            [(3, 8, [7, 7], 2), (16, 24, [3, 3], 2), (8, 12, [1, 1], 2), (40, 24, [1, 5], 1), (32, 8, [3, 3], 1), (24, 1, [3, 3], 1)];
        for device in [Device::flex(), Device::flex().autodiff()] {
            let training = device.is_autodiff();
            let burn = Ops::new(&device, DType::F32, Path::Burn).unwrap();
            for (cin, cout, kernel, stride) in shapes {
                let conv = crate::layers::conv(cin, cout, kernel, stride, &device);
                let x = Tensor::<4>::random([2, cin, 11, 14], Distribution::Normal(0.0, 1.0), &device);
                let x = if training { x.require_grad() } else { x };
                for activation in [Activation::Identity, Activation::Relu, Activation::Sigmoid, Activation::Tanh] {
                    for ops in fast_paths(&device) {
                        let what = format!("{cin}→{cout} {kernel:?} /{stride} {activation:?} on {}", ops.path().name());
                        // Each backward consumes its graph: a reference per comparison.
                        let reference = burn.conv(&conv, x.clone(), activation);
                        let ours = ops.conv(&conv, x.clone(), activation);
                        let err = max_scaled_error(ours.clone(), reference.clone());
                        assert!(err < 1e-4, "{what}: error {err}");
                        if training {
                            // Where a pre-activation lies within rounding of
                            // zero, ReLU's derivative may flip between the two
                            // sums (one flip among these ~10³ outputs is a few
                            // per cent of the gradient: seen once on CI). The
                            // subgradient at a tie is a free choice, so the
                            // reference takes our side of it, as the kernels'
                            // own test does; the outputs are compared above.
                            let reference = match activation {
                                Activation::Relu => burn.conv(&conv, x.clone(), Activation::Identity) * ours.clone().detach().greater_elem(0.0).float(),
                                _ => reference,
                            };
                            let g = Tensor::<4>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
                            let (go, gr) = ((ours * g.clone()).sum().backward(), (reference.clone() * g).sum().backward());
                            let w = conv.weight.val();
                            let dx = relative_l2(x.grad(&go).unwrap(), x.grad(&gr).unwrap());
                            let dw = relative_l2(w.grad(&go).unwrap(), w.grad(&gr).unwrap());
                            assert!(dx < 1e-5 && dw < 1e-5, "{what}: gradient errors x {dx}, weight {dw}");
                        }
                    }
                }
            }
            // conv(h ‖ c) = split: c's response once, h's per call.
            let conv = crate::layers::conv(40, 24, [1, 5], 1, &device);
            let (h, c) = (
                Tensor::<4>::random([2, 24, 7, 9], Distribution::Normal(0.0, 1.0), &device),
                Tensor::<4>::random([2, 16, 7, 9], Distribution::Normal(0.0, 1.0), &device),
            );
            let whole = burn.conv(&conv, Tensor::cat(vec![h.clone(), c.clone()], 1), Activation::Tanh);
            for ops in Ops::available(&device, DType::F32) {
                let split = ops.split(&[&conv], 24..40, c.clone());
                let err = max_scaled_error(ops.conv_split(&split, h.clone(), Activation::Tanh), whole.clone());
                assert!(err < 1e-5, "{:?} (training: {training}): split differs by {err}", ops.path());
            }
        }
    }
}
