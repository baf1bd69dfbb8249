//! An estimate of the memory a forward (inference) or a training step
//! needs, from the sizes alone, so that a run or a prediction too large for
//! the machine is refused before it starts rather than aborted by the
//! allocator part-way. It counts the terms that grow with the image: the
//! all-pairs correlation volumes, the encoders' feature maps and, in
//! training, every iteration's activations kept for the backward pass. It
//! leans high (each retained tensor counted with its gradient); the test in
//! `tests/memory.rs` holds it between the measured rise of the peak resident
//! set and eight times it: 1.4–2.5× when measured first in a process, up to
//! about 7× once the allocator's pools are warm (BENCHMARKS.md, "Peak
//! memory").

use ramdepth_model::config::RamDepthConfig;
use ramdepth_model::geometry::SCALE;

/// What a forward is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Work {
    /// No graph kept: one iteration's tensors live at a time.
    Inference,
    /// A training step: every iteration's activations kept, gradients too.
    Training,
}

/// Bytes of a forward of `batch` samples at `height × width` with
/// `sources` views and `iterations` updates, in f32.
pub fn estimate_bytes(cfg: &RamDepthConfig, height: usize, width: usize, sources: usize, iterations: usize, batch: usize, work: Work) -> u128 {
    const F32: u128 = 4;
    let (b, s, it) = (batch as u128, sources as u128, iterations as u128);
    let full = height as u128 * width as u128;
    let p = (height / SCALE) as u128 * (width / SCALE) as u128;
    // Encoder maps: the stem and first stage at 1/2, then 1/4 and 1/8;
    // in training, about eight maps per stage kept for the backward.
    let [c0, c1, c2, c3] = cfg.stage_channels.map(|c| c as u128);
    let stem = cfg.stem_channels as u128;
    let per_view = (stem + c0) * full / 4 + c1 * full / 16 + (c2 + c3 + cfg.feature_dim as u128) * full / 64;
    let views = s + 2; // the sources, the reference through both encoders
                       // Inference above the threshold reads correlations on demand: one
                       // chunk of sampled features instead of the volumes.
    let on_demand = work == Work::Inference
        && s * ramdepth_model::correlation::volume_bytes(batch, height / SCALE, width / SCALE) > ramdepth_model::correlation::ON_DEMAND_ABOVE_BYTES;
    let volume = if on_demand { 4 * ramdepth_model::correlation::ON_DEMAND_CHUNK_ELEMENTS as u128 } else { b * s * p * p };
    let z = cfg.samples() as u128;
    let gru_in = (cfg.hidden_dim + cfg.context_dim + cfg.motion_dim) as u128;
    let [k0, k1] = cfg.corr_dims.map(|c| c as u128);
    let [d0, d1] = cfg.depth_dims.map(|c| c as u128);
    let step_channels = 3 * z
        + k0
        + k1
        + d0
        + d1
        + cfg.motion_dim as u128
        + 6 * cfg.hidden_dim as u128
        + 3 * gru_in
        + cfg.offset_dim as u128
        + cfg.head_dim as u128
        + cfg.upsample_dim as u128
        + 9 * (SCALE * SCALE) as u128;
    let step = b * (step_channels * p + 2 * full);
    // In inference only a layer's input, output and one temporary of the
    // widest stage live at once, besides the 1/8 features each view keeps.
    let widest = 3 * stem.max(c0) * full / 4 + (c3 + cfg.feature_dim as u128) * full / 64;
    let elements = match work {
        Work::Inference => b * views * widest + volume + 2 * step,
        // Each kept tensor once more for its gradient; the volume also
        // keeps its two matmul inputs' gradients (small beside it).
        Work::Training => 2 * (b * views * per_view * 8 + volume + it * step),
    };
    elements * F32
}

/// The memory this machine has free for a new job: `MemAvailable` of
/// `/proc/meminfo`, `None` where it cannot be read.
pub fn available_bytes() -> Option<u128> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u128 = text.lines().find_map(|l| l.strip_prefix("MemAvailable:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}

/// Refuses `need` bytes for `what` beyond `max` (a `--max-memory` or config
/// limit) or, without one, beyond the memory this machine has free.
pub fn check(what: impl Into<String>, need: u128, max: Option<u128>) -> Result<(), crate::RuntimeError> {
    let (limit, limit_from) = match max {
        Some(m) => (m, "allowed (the memory limit set)"),
        None => match available_bytes() {
            Some(a) => (a, "available on this machine"),
            None => return Ok(()),
        },
    };
    if need > limit {
        return Err(crate::RuntimeError::TooLarge { what: what.into(), need, limit, limit_from });
    }
    Ok(())
}

/// GiB as bytes (for a `--max-memory` given in GiB); `None` unless finite and positive.
pub fn gib_to_bytes(gib: f64) -> Option<u128> {
    (gib.is_finite() && gib > 0.0).then_some((gib * (1u64 << 30) as f64) as u128)
}

/// `bytes` as "12.3 GiB".
pub fn gib(bytes: u128) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u128 << 30) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_volume_dominates_large_inputs_and_training_costs_more() {
        let cfg = RamDepthConfig::paper();
        let small = estimate_bytes(&cfg, 384, 512, 4, 40, 1, Work::Inference);
        let large = estimate_bytes(&cfg, 576, 768, 4, 40, 1, Work::Inference);
        // 2.25 times the pixels, more than 2.25 times the memory: below the
        // on-demand threshold the volume grows with their square.
        assert!(4 * large > 9 * small, "{small} → {large}");
        let train = estimate_bytes(&cfg, 384, 512, 4, 40, 1, Work::Training);
        assert!(train > 2 * small);
        // 100000² pixels in training: (1.56·10⁸)² volume entries, 98 PB.
        assert!(estimate_bytes(&cfg, 100_000, 100_000, 1, 1, 1, Work::Training) > 1u128 << 56);
        // In inference above the threshold, on demand: linear in the pixels.
        let photo = estimate_bytes(&cfg, 1200, 1600, 4, 40, 1, Work::Inference);
        let double = estimate_bytes(&cfg, 2400, 1600, 4, 40, 1, Work::Inference);
        assert!(double < 2 * photo + (1 << 20) && double > photo, "{photo} → {double}");
    }
}
