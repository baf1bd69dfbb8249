//! Choosing the backend at run time (burn 0.22 has no backend type parameter).

use burn::tensor::Device;

use crate::error::RuntimeError;

/// The backends a user can name: `flex` (default CPU), `ndarray`, `wgpu`
/// (with the `wgpu` cargo feature) and `cuda` (with `cuda`). The GPU
/// backends take an index, `cuda:1` or `wgpu:0` (the first discrete GPU);
/// without one, `cuda` is GPU 0 and `wgpu` the default adapter.
pub const DEVICE_NAMES: &[&str] = &["flex", "ndarray", "wgpu", "wgpu:N", "cuda", "cuda:N"];

/// A device name taken apart: its backend and the GPU index, if any.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeviceName<'a> {
    pub backend: &'a str,
    pub index: Option<usize>,
}

impl<'a> DeviceName<'a> {
    /// Parses `flex`, `ndarray`, `wgpu`, `wgpu:N`, `cuda` or `cuda:N`
    /// (whether or not this build has the backend).
    pub fn parse(name: &'a str) -> Result<Self, RuntimeError> {
        let unknown = || RuntimeError::UnknownDevice { name: name.into(), expected: DEVICE_NAMES.join(", ") };
        let (backend, index) = match name.split_once(':') {
            Some((backend, index)) => (backend, Some(index.parse::<usize>().map_err(|_| unknown())?)),
            None => (name, None),
        };
        match (backend, index) {
            ("flex" | "ndarray", None) | ("wgpu" | "cuda", _) => Ok(Self { backend, index }),
            _ => Err(unknown()),
        }
    }

    /// The name of the device `offset` places after this one: itself at 0,
    /// the same CPU device (replicas share it), the next GPU indices.
    pub fn offset(&self, offset: usize) -> String {
        match (self.backend, self.index, offset) {
            (backend, None, 0) | (backend @ ("flex" | "ndarray"), _, _) => backend.to_string(),
            (backend, index, offset) => format!("{backend}:{}", index.unwrap_or(0) + offset),
        }
    }
}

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
pub fn device_by_name(name: &str) -> Result<Device, RuntimeError> {
    let parsed = DeviceName::parse(name)?;
    let not_built = |backend: &str| RuntimeError::BackendNotBuilt { backend: backend.into() };
    match (parsed.backend, parsed.index) {
        ("flex", _) => Ok(Device::flex()),
        #[allow(deprecated)]
        ("ndarray", _) => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        ("wgpu", None) => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(feature = "wgpu")]
        ("wgpu", Some(i)) => Ok(Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i))),
        #[cfg(feature = "cuda")]
        ("cuda", index) => {
            let index = index.unwrap_or(0);
            let count = cuda_driver::gpu_count()?;
            if index >= count {
                return Err(RuntimeError::NoCudaDevice { index, count });
            }
            Ok(Device::cuda(index))
        }
        (backend, _) => Err(not_built(backend)),
    }
}

/// The CUDA driver, asked before burn is: burn's cuda backend (cudarc) panics
/// where the driver library cannot be loaded, and fails later, on first use,
/// where it has no GPU.
#[cfg(feature = "cuda")]
mod cuda_driver {
    use std::ffi::{c_char, c_int, c_uint, CStr};
    use std::sync::OnceLock;

    use crate::error::RuntimeError;

    /// The names cudarc tries first for the driver library.
    #[cfg(not(windows))]
    pub(super) const LIBRARIES: &[&str] = &["libcuda.so.1", "libcuda.so"];
    #[cfg(windows)]
    pub(super) const LIBRARIES: &[&str] = &["nvcuda.dll"];

    /// The number of GPUs the driver sees, asked once per process; an error
    /// where the driver cannot be loaded, fails to start or sees none.
    pub(super) fn gpu_count() -> Result<usize, RuntimeError> {
        static COUNT: OnceLock<Result<usize, String>> = OnceLock::new();
        match COUNT.get_or_init(|| gpu_count_from(LIBRARIES)) {
            Ok(0) => Err(RuntimeError::NoCudaDriver { reason: "the CUDA driver sees no GPU".into() }),
            Ok(count) => Ok(*count),
            Err(reason) => Err(RuntimeError::NoCudaDriver { reason: reason.clone() }),
        }
    }

    /// Loads the first of `libraries` that loads, starts the driver
    /// (`cuInit`, which is idempotent: cudarc calls it again) and counts
    /// its GPUs; the error says what failed, as the reason of
    /// [`RuntimeError::NoCudaDriver`].
    pub(super) fn gpu_count_from(libraries: &[&str]) -> Result<usize, String> {
        let mut first_error = None;
        let library = libraries.iter().find_map(|name| {
            // SAFETY: loading the driver library runs its initialisers, as
            // cudarc's own loading of it does.
            unsafe { libloading::Library::new(name) }.map_err(|e| first_error.get_or_insert(e.to_string()).clone()).ok()
        });
        let Some(library) = library else {
            return Err(format!("no CUDA driver ({} not loadable: {})", libraries.first().unwrap_or(&"the driver library"), first_error.unwrap_or_default()));
        };
        type CuInit = unsafe extern "C" fn(c_uint) -> c_int;
        type CuDeviceGetCount = unsafe extern "C" fn(*mut c_int) -> c_int;
        type CuGetErrorName = unsafe extern "C" fn(c_int, *mut *const c_char) -> c_int;
        // SAFETY: these are the driver API's signatures (cuda.h); CUresult
        // is a C enum, an int.
        let count = unsafe {
            let symbol_error = |e: libloading::Error| format!("the CUDA driver library has no driver API ({e})");
            let init = library.get::<CuInit>(b"cuInit\0").map_err(symbol_error)?;
            let device_count = library.get::<CuDeviceGetCount>(b"cuDeviceGetCount\0").map_err(symbol_error)?;
            let error_name = |code: c_int| {
                let mut name: *const c_char = std::ptr::null();
                match library.get::<CuGetErrorName>(b"cuGetErrorName\0") {
                    Ok(get) if get(code, &mut name) == 0 && !name.is_null() => CStr::from_ptr(name).to_string_lossy().into_owned(),
                    _ => "unknown".into(),
                }
            };
            let code = init(0);
            if code != 0 {
                return Err(format!("the CUDA driver does not start (cuInit: error {code}, {})", error_name(code)));
            }
            let mut count: c_int = 0;
            let code = device_count(&mut count);
            if code != 0 {
                return Err(format!("the CUDA driver cannot count its GPUs (cuDeviceGetCount: error {code}, {})", error_name(code)));
            }
            count
        };
        // Kept loaded: the started driver has threads running its code, and
        // cudarc's own handle to the same library follows.
        std::mem::forget(library);
        Ok(count.max(0) as usize)
    }
}

/// Float precisions a run can ask for.
pub const PRECISIONS: &[&str] = &["f32", "bf16", "f16"];

/// The device for a name with its default float type set to `precision`
/// (`f32`, `bf16`, `f16`). burn 0.22 has no autocast: a reduced precision
/// applies to every float tensor, weights and optimizer state included.
/// Refused where the device cannot compute in that type, or once the
/// device has already been used at another precision.
pub fn device_with_precision(name: &str, precision: &str) -> Result<Device, RuntimeError> {
    use burn::tensor::FloatDType;
    let mut device = device_by_name(name)?;
    let dtype = match precision {
        "f32" => FloatDType::F32,
        "bf16" => FloatDType::BF16,
        "f16" => FloatDType::F16,
        other => return Err(RuntimeError::UnknownPrecision { name: other.into(), expected: PRECISIONS.join(", ") }),
    };
    // One thread at a time between the check and the setting: two threads
    // asking for the same precision at once would otherwise both see the
    // default and the second be refused.
    static CONFIGURING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = CONFIGURING.lock().unwrap_or_else(|e| e.into_inner());
    if device.settings().float_dtype == dtype {
        return Ok(device);
    }
    if !device.supports_dtype(dtype) {
        return Err(RuntimeError::UnsupportedPrecision { device: name.into(), precision: precision.into() });
    }
    device.configure(dtype).map_err(|e| RuntimeError::PrecisionLocked { device: name.into(), precision: precision.into(), reason: e.to_string() })?;
    Ok(device)
}

/// The CPU's bf16 arithmetic, by its name (`AMX-BF16`, `AVX-512-BF16`),
/// or `None` where it has none (read from Linux's /proc/cpuinfo; `None`
/// elsewhere).
pub fn cpu_bf16() -> Option<&'static str> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let flags: Vec<&str> = info.lines().find(|l| l.starts_with("flags"))?.split_whitespace().collect();
    [("amx_bf16", "AMX-BF16"), ("avx512_bf16", "AVX-512-BF16")].into_iter().find(|(flag, _)| flags.contains(flag)).map(|(_, name)| name)
}

/// What a user should be told before running `precision` on the device
/// `name`, or `None`. On the CPU backends bf16 and f16 have no kernels of
/// their own: burn converts around its f32 ones, so they save memory and
/// cost time whatever the CPU has (BENCHMARKS.md, "Reduced precision",
/// has the figures the message quotes).
pub fn precision_note(name: &str, precision: &str) -> Option<String> {
    if !is_cpu_device_name(name) || precision == "f32" {
        return None;
    }
    let hardware = match cpu_bf16() {
        Some(isa) => format!("this CPU has {isa}, which these kernels do not use"),
        None => "this CPU has no bf16 arithmetic, neither AMX nor AVX-512-BF16".to_string(),
    };
    Some(format!(
        "{precision} on {name} is 2–5× slower than f32: its kernels convert to and from f32 ({hardware}). It saves memory; use f32 for speed on the CPU"
    ))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduced_precision_on_the_cpu_says_it_is_slower() {
        let note = precision_note("flex", "bf16").expect("a note for bf16 on flex");
        assert!(note.contains("slower than f32") && note.contains("use f32"), "{note}");
        assert!(precision_note("ndarray", "f16").is_some());
        assert_eq!(precision_note("flex", "f32"), None);
        assert_eq!(precision_note("cuda:0", "bf16"), None);
    }

    #[cfg(feature = "cuda")]
    #[test]
    fn a_missing_cuda_driver_is_an_error_not_a_panic() {
        let reason = cuda_driver::gpu_count_from(&["libcuda-ramdepth-missing.so.1"]).unwrap_err();
        assert!(reason.starts_with("no CUDA driver (libcuda-ramdepth-missing.so.1 not loadable: "), "{reason}");
        let message = RuntimeError::NoCudaDriver { reason }.to_string();
        assert!(message.starts_with("cuda: no CUDA driver") && message.ends_with("use --device flex or wgpu"), "{message}");
        // This machine's own driver: a GPU to use or the same refusal, never a panic.
        match device_by_name("cuda") {
            Ok(_) => assert!(cuda_driver::gpu_count().unwrap() > 0),
            Err(e) => assert!(matches!(e, RuntimeError::NoCudaDriver { .. }), "{e}"),
        }
        assert!(matches!(device_by_name("cuda:1000"), Err(RuntimeError::NoCudaDriver { .. } | RuntimeError::NoCudaDevice { index: 1000, .. })));
    }

    #[test]
    fn device_names_parse_with_their_index() {
        assert_eq!(DeviceName::parse("cuda:3").unwrap(), DeviceName { backend: "cuda", index: Some(3) });
        assert_eq!(DeviceName::parse("wgpu").unwrap().offset(0), "wgpu");
        assert_eq!(DeviceName::parse("wgpu").unwrap().offset(1), "wgpu:1");
        assert_eq!(DeviceName::parse("flex").unwrap().offset(3), "flex");
        for bad in ["flex:0", "cuda:", "cuda:-1", "metal", ""] {
            assert!(DeviceName::parse(bad).is_err(), "{bad}");
        }
    }
}
