//! Hyper-parameters of the network (docs/model.md, "Configurations").

use burn::config::Config;

/// Every width and switch of RAMDepth. `paper()` is the published network,
/// `tiny()` the small one the parity fixture and the tests use.
#[derive(Config, Debug, PartialEq)]
pub struct RamDepthConfig {
    /// Output channels of the 7×7 stem of both encoders.
    pub stem_channels: usize,
    /// Widths of the four residual stages (strides 1, 2, 2, 1).
    pub stage_channels: [usize; 4],
    /// Matching feature width F of `feature_encoder.out`.
    pub feature_dim: usize,
    /// GRU hidden state width (first half of `reference_encoder.out`).
    pub hidden_dim: usize,
    /// Context width (second half of `reference_encoder.out`).
    pub context_dim: usize,
    /// Hidden width of the offset head Θ.
    pub offset_dim: usize,
    /// Widths of `update.corr0` and `update.corr1`.
    pub corr_dims: [usize; 2],
    /// Widths of `update.depth0` and `update.depth1`.
    pub depth_dims: [usize; 2],
    /// Width of the motion features, the depth channel included.
    pub motion_dim: usize,
    /// Width of `update.head0`.
    pub head_dim: usize,
    /// Width of `upsample.conv0`.
    pub upsample_dim: usize,
    /// Lookup radius r: (2r+1)² samples per pixel.
    #[config(default = 4)]
    pub radius: usize,
    /// Learned offsets Θ on the sampling grid (ablation: false = fixed grid).
    #[config(default = true)]
    pub deformable: bool,
    /// Learned convex ×8 upsampling (ablation: false = bilinear).
    #[config(default = true)]
    pub convex_upsampling: bool,
    /// BatchNorm epsilon.
    #[config(default = 1e-5)]
    pub bn_epsilon: f64,
    /// BatchNorm running-statistics momentum (PyTorch convention).
    #[config(default = 0.1)]
    pub bn_momentum: f64,
    /// Bias of the depth head (`update.head1`) at initialisation, the
    /// untrained model's depth step in pose-normalised units; `None` keeps
    /// burn's random bias, with which a fresh model's first steps can be
    /// negative and its lookups land behind the cameras and read zero until
    /// training fixes the sign (BENCHMARKS.md, "Learning experiments"). Weights loaded
    /// from a file replace it.
    pub initial_step: Option<f64>,
    /// The frame of the lookup window: `None` or `Image` the paper's image
    /// axes; `Epipolar` along the epipolar line ([`crate::window`]).
    pub window: Option<crate::window::Window>,
    /// With the epipolar window: the along-axis spacing as the pixel shift
    /// of this relative depth change (e.g. 0.1); `None`: one pixel.
    pub epipolar_step: Option<f64>,
}

impl RamDepthConfig {
    /// The network of the paper (7.89 M parameters).
    pub fn paper() -> Self {
        Self::new(64, [64, 96, 128, 128], 256, 128, 128, 256, [256, 192], [128, 64], 128, 64, 384)
    }

    /// The small network of the parity fixture (159,210 parameters).
    pub fn tiny() -> Self {
        Self::new(8, [8, 12, 16, 16], 16, 16, 16, 32, [32, 24], [16, 8], 16, 8, 48)
    }

    /// A preset by name: `paper` or `tiny`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Samples per pixel of the lookup window, Z = (2r+1)².
    pub fn samples(&self) -> usize {
        (2 * self.radius + 1).pow(2)
    }

    /// Width of `reference_encoder.out`: hidden state and context.
    pub fn reference_dim(&self) -> usize {
        self.hidden_dim + self.context_dim
    }
}
