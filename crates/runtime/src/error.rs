//! Errors of choosing a device and its precision, and of the memory guard.

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RuntimeError {
    #[error("unknown device `{name}`: expected one of {expected}")]
    UnknownDevice { name: String, expected: String },
    #[error("this build has no {backend} backend: rebuild with `--features {backend}`")]
    BackendNotBuilt { backend: String },
    /// The cuda backend is built in but this machine cannot run it: no
    /// driver library, a driver that fails to start, or one with no GPU.
    #[error("cuda: {reason}; is there an NVIDIA GPU and driver? use --device flex or wgpu")]
    NoCudaDriver { reason: String },
    #[error("cuda:{index}: the CUDA driver sees {count} GPU{}, numbered from 0", if *count == 1 { "" } else { "s" })]
    NoCudaDevice { index: usize, count: usize },
    #[error("unknown precision `{name}`: expected one of {expected}")]
    UnknownPrecision { name: String, expected: String },
    #[error("the {device} device cannot compute in {precision}")]
    UnsupportedPrecision { device: String, precision: String },
    #[error("cannot switch the {device} device to {precision} ({reason}): set the precision before anything runs on it")]
    PrecisionLocked { device: String, precision: String, reason: String },
    #[error(
        "{what} needs about {} (estimate), more than {} {limit_from}: choose a smaller size, fewer sources or iterations, or raise the limit",
        crate::memory::gib(*need), crate::memory::gib(*limit)
    )]
    TooLarge { what: String, need: u128, limit: u128, limit_from: &'static str },
}
