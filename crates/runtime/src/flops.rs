//! Analytic floating-point operation count of a forward pass (multiply and
//! add counted separately), for reporting achieved GFLOP/s in benchmarks.
//! Convolutions and the correlation matmul only: the element-wise work is a
//! rounding error next to them.

use ramdepth_model::config::RamDepthConfig;
use ramdepth_model::geometry::SCALE;

fn conv(cin: usize, cout: usize, kh: usize, kw: usize, ho: usize, wo: usize) -> u64 {
    2 * (cin * cout * kh * kw * ho * wo) as u64
}

fn encoder(cfg: &RamDepthConfig, height: usize, width: usize, out: usize) -> u64 {
    let (mut h, mut w) = (height / 2, width / 2);
    let mut flops = conv(3, cfg.stem_channels, 7, 7, h, w);
    let mut cin = cfg.stem_channels;
    for (&cout, stride) in cfg.stage_channels.iter().zip([1, 2, 2, 1]) {
        h /= stride;
        w /= stride;
        flops += conv(cin, cout, 3, 3, h, w) + 3 * conv(cout, cout, 3, 3, h, w);
        if stride != 1 || cin != cout {
            flops += conv(cin, cout, 1, 1, h, w);
        }
        cin = cout;
    }
    flops + conv(cin, out, 1, 1, h, w)
}

/// FLOPs of one forward at `height × width` with `sources` views and
/// `iterations` updates, upsampling `upsampled` of them.
pub fn forward_flops(cfg: &RamDepthConfig, height: usize, width: usize, sources: usize, iterations: usize, upsampled: usize) -> u64 {
    let (h, w) = (height / SCALE, width / SCALE);
    let hw = (h * w) as u64;
    let z = cfg.samples();
    let mut flops = encoder(cfg, height, width, cfg.feature_dim) * (sources as u64 + 1)
        + encoder(cfg, height, width, cfg.reference_dim())
        + sources as u64 * 2 * cfg.feature_dim as u64 * hw * hw;
    let gru_in = cfg.hidden_dim + cfg.context_dim + cfg.motion_dim;
    let [c0, c1] = cfg.corr_dims;
    let [d0, d1] = cfg.depth_dims;
    let mut step = conv(z, c0, 1, 1, h, w)
        + conv(c0, c1, 3, 3, h, w)
        + conv(1, d0, 7, 7, h, w)
        + conv(d0, d1, 3, 3, h, w)
        + conv(c1 + d1, cfg.motion_dim - 1, 3, 3, h, w)
        + 3 * (conv(gru_in, cfg.hidden_dim, 1, 5, h, w) + conv(gru_in, cfg.hidden_dim, 5, 1, h, w))
        + conv(cfg.hidden_dim, cfg.head_dim, 3, 3, h, w)
        + conv(cfg.head_dim, 1, 3, 3, h, w);
    if cfg.deformable {
        step += conv(cfg.context_dim + cfg.hidden_dim + 1, cfg.offset_dim, 3, 3, h, w) + conv(cfg.offset_dim, 2 * z, 1, 1, h, w);
    }
    flops += iterations as u64 * step;
    if cfg.convex_upsampling {
        let up = conv(cfg.hidden_dim + cfg.reference_dim(), cfg.upsample_dim, 3, 3, h, w) + conv(cfg.upsample_dim, 9 * SCALE * SCALE, 1, 1, h, w);
        flops += upsampled as u64 * up;
    }
    flops
}
