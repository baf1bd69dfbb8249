//! Choosing the backend at run time (burn 0.22 has no backend type parameter).

use burn::tensor::Device;

/// The backends a user can name: `flex` (default CPU), `ndarray`, `wgpu`
/// (with the `wgpu` cargo feature).
pub const DEVICE_NAMES: &[&str] = &["flex", "ndarray", "wgpu"];

/// The device for a name; never guesses a GPU on its own.
pub fn device_by_name(name: &str) -> Result<Device, String> {
    match name {
        "flex" => Ok(Device::flex()),
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Err("this build has no wgpu backend: rebuild with `--features wgpu`".into()),
        other => Err(format!("unknown device `{other}`: expected one of {}", DEVICE_NAMES.join(", "))),
    }
}
