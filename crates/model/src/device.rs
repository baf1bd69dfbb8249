//! Choosing the backend at run time (burn 0.22 has no backend type parameter).

use burn::tensor::Device;

use crate::error::ModelError;

/// The backends a user can name: `flex` (default CPU), `ndarray`, `wgpu`
/// (with the `wgpu` cargo feature).
pub const DEVICE_NAMES: &[&str] = &["flex", "ndarray", "wgpu"];

/// Whether a device name is one of the CPU backends (its tensors live in
/// the host's memory).
pub fn is_cpu_device_name(name: &str) -> bool {
    matches!(name, "flex" | "ndarray")
}

/// Whether a device is one of the CPU backends.
pub fn is_cpu(device: &Device) -> bool {
    let device = if device.is_autodiff() { device.clone().inner() } else { device.clone() };
    #[allow(deprecated)]
    let ndarray = Device::ndarray();
    device == Device::flex() || device == ndarray
}

/// The device for a name; never guesses a GPU on its own.
pub fn device_by_name(name: &str) -> Result<Device, ModelError> {
    match name {
        "flex" => Ok(Device::flex()),
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Err(ModelError::BackendNotBuilt { backend: "wgpu".into() }),
        other => Err(ModelError::UnknownDevice { name: other.into(), expected: DEVICE_NAMES.join(", ") }),
    }
}

/// Float precisions a run can ask for.
pub const PRECISIONS: &[&str] = &["f32", "bf16", "f16"];

/// The device for a name with its default float type set to `precision`
/// (`f32`, `bf16`, `f16`). burn 0.22 has no autocast: a reduced precision
/// applies to every float tensor, weights and optimizer state included.
/// Refused where the device cannot compute in that type, or once the
/// device has already been used at another precision.
pub fn device_with_precision(name: &str, precision: &str) -> Result<Device, ModelError> {
    use burn::tensor::FloatDType;
    let mut device = device_by_name(name)?;
    let dtype = match precision {
        "f32" => FloatDType::F32,
        "bf16" => FloatDType::BF16,
        "f16" => FloatDType::F16,
        other => return Err(ModelError::UnknownPrecision { name: other.into(), expected: PRECISIONS.join(", ") }),
    };
    if device.settings().float_dtype == dtype {
        return Ok(device);
    }
    if !device.supports_dtype(dtype) {
        return Err(ModelError::UnsupportedPrecision { device: name.into(), precision: precision.into() });
    }
    device.configure(dtype).map_err(|e| ModelError::PrecisionLocked { device: name.into(), precision: precision.into(), reason: e.to_string() })?;
    Ok(device)
}

/// Makes the calling thread one of the threads of rayon's global pool (the
/// pool burn-flex and the model's own kernels run on), with the usual
/// thread count (`RAYON_NUM_THREADS` or one per CPU). Call it once, first
/// thing in `main`, before anything runs on a CPU device; later calls, or
/// calls after the pool has started, do nothing and return `false`.
///
/// Why: otherwise every parallel operation hands its work from the calling
/// thread to the pool's workers and sleeps until they finish, and on a
/// small model most operations are too short for that hand-off, and the
/// tiny model's training step is markedly faster with it (BENCHMARKS.md,
/// "Kernels and profiles"). Large ones do not change.
pub fn join_cpu_pool() -> bool {
    rayon::ThreadPoolBuilder::new().use_current_thread().build_global().is_ok()
}
