//! Errors of choosing a device and its precision, and of the memory guard.

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RuntimeError {
    #[error("unknown device `{name}`: expected one of {expected}")]
    UnknownDevice { name: String, expected: String },
    #[error("this build has no {backend} backend: rebuild with `--features {backend}`")]
    BackendNotBuilt { backend: String },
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
