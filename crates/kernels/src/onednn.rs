//! oneDNN's convolutions, loaded at run time where oneDNN 3.x
//! (`libdnnl.so.3`: PyPI's `onednn-cpu-gomp`, most distributions) or 2.x
//! (`libdnnl.so.2`: Debian/Ubuntu's `apt-get install libdnnl2`) is
//! installed, or the file that [`Settings::library`] names. What to load,
//! and whether to use it at all, is configuration ([`configure`]): this
//! crate reads no environment variables (the `ramdepth` binary maps
//! `RAMDEPTH_ONEDNN` and `RAMDEPTH_ONEDNN_LIBRARY` onto it).
//!
//! Why: oneDNN is what PyTorch's CPU convolutions run on, and its JIT
//! kernels are faster than the GEMM-based convolutions of `shifted_conv`
//! (BENCHMARKS.md, "Kernels and profiles"). Loading it with `dlopen` keeps
//! it optional: without the library the model runs on the crate's own
//! convolutions, and nothing extra is needed to build.
//!
//! Each convolution geometry gets a plan, made once and cached: oneDNN's
//! primitives (forward, and for training the backward-data and
//! backward-weights ones) with the memory layouts oneDNN picks for them
//! (`format_tag::any`, usually channel-blocked), and the reorders between
//! those and burn's NCHW. The reordered copies live in scratch buffers kept
//! between calls.
//!
//! Both C APIs are bound (each ABI is stable within its major version):
//! 2.x describes memory with a struct of fixed size (696 bytes, its
//! `dnnl_types.h`'s) and operations with op descriptors; 3.x with opaque
//! handles and one call per primitive descriptor. Both pass descriptors by
//! pointer, so the calls they share are bound once.

use std::collections::HashMap;
use std::ffi::{c_char, c_int, c_void};
use std::sync::{Mutex, OnceLock};

/// `sizeof(dnnl_memory_desc_t)` in oneDNN 2.x.
const MEMORY_DESC_BYTES: usize = 696;
/// `sizeof(dnnl_convolution_desc_t)` is 5,976 in oneDNN 2.x; room to spare.
const OP_DESC_BYTES: usize = 8192;

#[repr(C, align(8))]
#[derive(Clone, Copy)]
struct MemoryDesc([u8; MEMORY_DESC_BYTES]);

#[repr(C, align(8))]
struct OpDesc([u8; OP_DESC_BYTES]);

type Dims = [i64; 12];
type Handle = *mut c_void;
type Status = c_int;

#[repr(C)]
struct ExecArg {
    arg: c_int,
    memory: Handle,
}

#[repr(C)]
struct Version {
    major: c_int,
    minor: c_int,
    patch: c_int,
    hash: *const c_char,
    cpu_runtime: u32,
    gpu_runtime: u32,
}

// Enumerations common to oneDNN 2.x and 3.x (`dnnl_types.h`).
const SUCCESS: Status = 0;
const ENGINE_CPU: c_int = 1;
const STREAM_DEFAULT: u32 = 1;
const F32: c_int = 3;
const TAG_ANY: c_int = 1;
const TAG_A: c_int = 2;
const TAG_ABCD: c_int = 5;
const FORWARD_TRAINING: c_int = 64;
const FORWARD_INFERENCE: c_int = 96;
const CONVOLUTION_DIRECT: c_int = 1;
const QUERY_SRC: c_int = 129;
const QUERY_DIFF_SRC: c_int = 130;
const QUERY_WEIGHTS: c_int = 131;
const QUERY_DIFF_WEIGHTS: c_int = 132;
const QUERY_DST: c_int = 133;
const QUERY_DIFF_DST: c_int = 134;
const ARG_SRC: c_int = 1;
const ARG_DST: c_int = 17;
const ARG_WEIGHTS: c_int = 33;
const ARG_BIAS: c_int = 41;
const ARG_DIFF_SRC: c_int = 129;
const ARG_DIFF_DST: c_int = 145;
const ARG_DIFF_WEIGHTS: c_int = 161;
const ARG_DIFF_BIAS: c_int = 169;

/// The enumerations that changed between the major versions.
struct Enums {
    /// `dnnl_acdb`, also called `nhwc`.
    tag_nhwc: c_int,
    relu: c_int,
    tanh: c_int,
    logistic: c_int,
}

const ENUMS_2: Enums = Enums { tag_nhwc: 20, relu: 0x1f, tanh: 0x2f, logistic: 0xaf };
const ENUMS_3: Enums = Enums { tag_nhwc: 22, relu: 0x20, tanh: 0x21, logistic: 0x29 };

/// Sets of the library's functions, looked up once.
macro_rules! api {
    ($(struct $set:ident { $($name:ident: fn($($arg:ty),*) -> $ret:ty;)* })*) => {$(
        #[allow(non_snake_case)]
        #[derive(Clone, Copy)]
        struct $set {
            $($name: unsafe extern "C" fn($($arg),*) -> $ret,)*
        }

        impl $set {
            /// # Safety
            /// `library` must be a oneDNN whose functions have these signatures.
            unsafe fn load(library: &libloading::Library) -> Result<Self, libloading::Error> {
                unsafe { Ok(Self { $($name: *library.get(concat!(stringify!($name), "\0").as_bytes())?,)* }) }
            }
        }
    )*};
}

// A memory descriptor travels as a pointer in both versions: to the
// struct in 2.x, the opaque handle itself in 3.x (`*const c_void` here).
api! {
    struct Api {
        dnnl_version: fn() -> *const Version;
        dnnl_engine_create: fn(*mut Handle, c_int, usize) -> Status;
        dnnl_stream_create: fn(*mut Handle, Handle, u32) -> Status;
        dnnl_memory_desc_equal: fn(*const c_void, *const c_void) -> c_int;
        dnnl_memory_desc_get_size: fn(*const c_void) -> usize;
        dnnl_primitive_attr_create: fn(*mut Handle) -> Status;
        dnnl_primitive_attr_destroy: fn(Handle) -> Status;
        dnnl_primitive_attr_set_post_ops: fn(Handle, Handle) -> Status;
        dnnl_post_ops_create: fn(*mut Handle) -> Status;
        dnnl_post_ops_destroy: fn(Handle) -> Status;
        dnnl_primitive_desc_query_md: fn(Handle, c_int, c_int) -> *const c_void;
        dnnl_primitive_desc_destroy: fn(Handle) -> Status;
        dnnl_primitive_create: fn(*mut Handle, Handle) -> Status;
        dnnl_primitive_destroy: fn(Handle) -> Status;
        dnnl_reorder_primitive_desc_create: fn(*mut Handle, *const c_void, Handle, *const c_void, Handle, Handle) -> Status;
        dnnl_memory_create: fn(*mut Handle, *const c_void, Handle, Handle) -> Status;
        dnnl_memory_destroy: fn(Handle) -> Status;
        dnnl_primitive_execute: fn(Handle, Handle, c_int, *const ExecArg) -> Status;
        dnnl_stream_wait: fn(Handle) -> Status;
    }
    struct Api2 {
        dnnl_memory_desc_init_by_tag: fn(*mut MemoryDesc, c_int, *const i64, c_int, c_int) -> Status;
        dnnl_dilated_convolution_forward_desc_init: fn(
            *mut OpDesc, c_int, c_int, *const c_void, *const c_void, *const c_void, *const c_void,
            *const i64, *const i64, *const i64, *const i64
        ) -> Status;
        dnnl_dilated_convolution_backward_data_desc_init: fn(
            *mut OpDesc, c_int, *const c_void, *const c_void, *const c_void, *const i64, *const i64, *const i64, *const i64
        ) -> Status;
        dnnl_dilated_convolution_backward_weights_desc_init: fn(
            *mut OpDesc, c_int, *const c_void, *const c_void, *const c_void, *const c_void,
            *const i64, *const i64, *const i64, *const i64
        ) -> Status;
        dnnl_primitive_desc_create: fn(*mut Handle, *const c_void, Handle, Handle, Handle) -> Status;
        dnnl_post_ops_append_eltwise: fn(Handle, f32, c_int, f32, f32) -> Status;
        dnnl_post_ops_append_sum: fn(Handle, f32) -> Status;
    }
    struct Api3 {
        dnnl_memory_desc_create_with_tag: fn(*mut Handle, c_int, *const i64, c_int, c_int) -> Status;
        dnnl_memory_desc_clone: fn(*mut Handle, *const c_void) -> Status;
        dnnl_memory_desc_destroy: fn(Handle) -> Status;
        dnnl_convolution_forward_primitive_desc_create: fn(
            *mut Handle, Handle, c_int, c_int, *const c_void, *const c_void, *const c_void, *const c_void,
            *const i64, *const i64, *const i64, *const i64, Handle
        ) -> Status;
        dnnl_convolution_backward_data_primitive_desc_create: fn(
            *mut Handle, Handle, c_int, *const c_void, *const c_void, *const c_void,
            *const i64, *const i64, *const i64, *const i64, Handle, Handle
        ) -> Status;
        dnnl_convolution_backward_weights_primitive_desc_create: fn(
            *mut Handle, Handle, c_int, *const c_void, *const c_void, *const c_void, *const c_void,
            *const i64, *const i64, *const i64, *const i64, Handle, Handle
        ) -> Status;
        dnnl_post_ops_append_eltwise: fn(Handle, c_int, f32, f32) -> Status;
        dnnl_post_ops_append_sum: fn(Handle, f32, i32, c_int) -> Status;
    }
}

/// The functions that differ between the major versions.
#[derive(Clone, Copy)]
enum Flavor {
    V2(Api2),
    V3(Api3),
}

/// A memory descriptor of either version, owned: 2.x's struct, or 3.x's
/// handle (destroyed on drop).
enum Desc {
    V2(Box<MemoryDesc>),
    V3 { handle: Handle, api: Api3 },
}

impl Desc {
    /// What the C functions take for it.
    fn ptr(&self) -> *const c_void {
        match self {
            Desc::V2(md) => &**md as *const MemoryDesc as *const c_void,
            Desc::V3 { handle, .. } => *handle as *const c_void,
        }
    }

    /// A copy of the descriptor at `ptr` (one a primitive descriptor owns).
    ///
    /// # Safety
    /// `ptr` must point to a valid descriptor of `flavor`'s version.
    unsafe fn copy_of(ptr: *const c_void, flavor: &Flavor) -> Option<Self> {
        match flavor {
            Flavor::V2(_) => Some(Desc::V2(Box::new(unsafe { *(ptr as *const MemoryDesc) }))),
            Flavor::V3(api) => {
                let mut handle = std::ptr::null_mut();
                check(unsafe { (api.dnnl_memory_desc_clone)(&mut handle, ptr) })?;
                Some(Desc::V3 { handle, api: *api })
            }
        }
    }
}

impl Clone for Desc {
    fn clone(&self) -> Self {
        match self {
            Desc::V2(md) => Desc::V2(md.clone()),
            Desc::V3 { api, .. } => unsafe { Desc::copy_of(self.ptr(), &Flavor::V3(*api)) }.expect("oneDNN memory_desc_clone"),
        }
    }
}

impl Drop for Desc {
    fn drop(&mut self) {
        if let Desc::V3 { handle, api } = self {
            unsafe { (api.dnnl_memory_desc_destroy)(*handle) };
        }
    }
}

/// One convolution: shapes in burn's terms.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Geometry {
    /// `[B, C_in, H, W]`.
    pub input: [usize; 4],
    /// `[C_out, C_in, k_h, k_w]`.
    pub weight: [usize; 4],
    pub stride: [usize; 2],
    /// `[(top, bottom), (left, right)]`.
    pub padding: [(usize, usize); 2],
    pub dilation: [usize; 2],
}

impl Geometry {
    /// `[B, C_out, H_out, W_out]`.
    pub fn output(&self) -> [usize; 4] {
        let [b, _, h, w] = self.input;
        let [cout, _, kh, kw] = self.weight;
        let size = |n: usize, (lo, hi): (usize, usize), k: usize, s: usize, d: usize| (n + lo + hi - d * (k - 1) - 1) / s + 1;
        [b, cout, size(h, self.padding[0], kh, self.stride[0], self.dilation[0]), size(w, self.padding[1], kw, self.stride[1], self.dilation[1])]
    }

    /// Multiply-adds × 2 of the forward.
    pub fn flops(&self) -> f64 {
        let [b, cout, ho, wo] = self.output();
        let [_, cin, kh, kw] = self.weight;
        2.0 * (b * cout * ho * wo) as f64 * (cin * kh * kw) as f64
    }

    /// Whether the kernel fits the padded input.
    fn valid(&self) -> bool {
        let [_, cin, h, w] = self.input;
        let [cout, wcin, kh, kw] = self.weight;
        let fits = |n: usize, (lo, hi): (usize, usize), k: usize, d: usize| n + lo + hi > d * (k - 1);
        cin == wcin
            && cin > 0
            && cout > 0
            && self.input[0] > 0
            && self.stride.iter().chain(&self.dilation).all(|&s| s > 0)
            && fits(h, self.padding[0], kh, self.dilation[0])
            && fits(w, self.padding[1], kw, self.dilation[1])
    }
}

/// An element-wise function applied to a convolution's output inside
/// oneDNN's kernel (a post-op), while the output is still in cache: the
/// ConvGRU's gates and the update's ReLUs, without a pass of their own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    Identity,
    Relu,
    Sigmoid,
    Tanh,
}

impl Activation {
    /// The same function on one value (where oneDNN is not used).
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Activation::Identity => v,
            Activation::Relu => v.max(0.0),
            Activation::Sigmoid => 1.0 / (1.0 + (-v).exp()),
            Activation::Tanh => v.tanh(),
        }
    }

    fn algorithm(self, enums: &Enums) -> Option<c_int> {
        match self {
            Activation::Identity => None,
            Activation::Relu => Some(enums.relu),
            Activation::Sigmoid => Some(enums.logistic),
            Activation::Tanh => Some(enums.tanh),
        }
    }
}

/// How the caller holds an input or output feature map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// burn's NCHW.
    Nchw,
    /// NHWC (channels last), the layout oneDNN's AVX-512 kernels (brgconv)
    /// choose for the encoder's convolutions: a chain of convolutions that
    /// keeps its maps in it skips the reorders to and from NCHW around each
    /// one.
    Nhwc,
}

impl Layout {
    fn tag(self, enums: &Enums) -> c_int {
        match self {
            Layout::Nchw => TAG_ABCD,
            Layout::Nhwc => enums.tag_nhwc,
        }
    }
}

/// What a plan serves: training (forward with a post-op and both
/// backwards, NCHW) or inference with a post-op, between the given layouts;
/// with `true` the convolution adds to what its output buffer holds before
/// the post-op ([`forward_into`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Mode {
    Training(Activation, bool),
    Inference(Activation, [Layout; 2], bool),
}

/// One argument of a primitive: its layout in burn's tensor and in oneDNN's
/// primitive, with the reorder between them where they differ.
struct Argument {
    id: c_int,
    user: Desc,
    inner: Desc,
    /// user → inner for inputs, inner → user for outputs.
    reorder: Option<Handle>,
    inner_bytes: usize,
}

/// A primitive with its inputs and outputs, in the order `execute` takes
/// their pointers.
struct Step {
    primitive: Handle,
    inputs: Vec<Argument>,
    outputs: Vec<Argument>,
    /// For an accumulating forward whose kernel writes another layout: the
    /// reorder of the caller's output buffer (the addend) into the kernel's.
    prefill: Option<Handle>,
}

/// The primitives of one geometry: the forward, and for training the two
/// backward ones.
struct Plan {
    forward: Step,
    backward_data: Option<Step>,
    backward_weights: Option<Step>,
}

/// Which convolution primitive: the forward (training or inference) or
/// one of the two backward ones.
#[derive(Clone, Copy)]
enum Pass {
    Forward(c_int),
    BackwardData,
    BackwardWeights,
}

/// The memory descriptors of a convolution: input, weights, bias, output.
struct ConvDescs {
    x: Desc,
    w: Desc,
    b: Desc,
    y: Desc,
}

/// A convolution's strides, dilations and paddings, as oneDNN takes them.
struct ConvDims {
    strides: Dims,
    dilates: Dims,
    left: Dims,
    right: Dims,
}

struct Runtime {
    api: Api,
    flavor: Flavor,
    enums: &'static Enums,
    engine: Handle,
    stream: Handle,
    plans: HashMap<(Geometry, Mode), Option<Plan>>,
    /// OpenMP's `omp_set_num_threads` and the thread count it started with.
    omp_set_num_threads: Option<unsafe extern "C" fn(c_int)>,
    max_threads: c_int,
    /// Reordered copies, one buffer per argument position (64-byte aligned
    /// inside), kept between calls: fresh buffers of these sizes cost as
    /// much in page faults as the copies.
    scratch: Vec<Vec<f32>>,
    _library: libloading::Library,
}

// SAFETY: oneDNN's engine, stream and primitives may be used from any
// thread; the mutex around the runtime serialises every use of them.
unsafe impl Send for Runtime {}

static RUNTIME: OnceLock<Option<Mutex<Runtime>>> = OnceLock::new();

/// Whether oneDNN is used and which file is loaded.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Settings {
    /// Never load oneDNN: the model runs on the crate's own convolutions.
    pub disabled: bool,
    /// The one library file to try; by default oneDNN 3.x and 2.x by their
    /// sonames (a wrong path shows as oneDNN not found).
    pub library: Option<std::path::PathBuf>,
}

static SETTINGS: OnceLock<Settings> = OnceLock::new();

/// Sets how oneDNN is found, once, before its first use. Refused, with the
/// settings in force, once they are fixed: by an earlier call or by oneDNN
/// having been looked up with the defaults.
pub fn configure(settings: Settings) -> Result<(), Settings> {
    let mut taken = false;
    let current = SETTINGS.get_or_init(|| {
        taken = true;
        settings.clone()
    });
    if taken || *current == settings {
        Ok(())
    } else {
        Err(current.clone())
    }
}

/// The settings in force (the defaults unless [`configure`]d).
pub fn settings() -> &'static Settings {
    SETTINGS.get_or_init(Settings::default)
}

/// Why oneDNN is not in use, if it is not (for `ramdepth bench` and the docs).
pub fn status() -> String {
    let settings = settings();
    if settings.disabled {
        return "oneDNN turned off; the model's own convolutions".into();
    }
    match runtime() {
        Some(rt) => {
            let rt = rt.lock().unwrap_or_else(|e| e.into_inner());
            // SAFETY: the library's own static version record.
            let v = unsafe { &*(rt.api.dnnl_version)() };
            format!("oneDNN {}.{}.{}", v.major, v.minor, v.patch)
        }
        None => match &settings.library {
            Some(path) => format!("oneDNN not loaded from {}; the model's own convolutions", path.display()),
            None => "oneDNN not found (libdnnl.so.3 or libdnnl.so.2); the model's own convolutions".into(),
        },
    }
}

/// Whether oneDNN is in use: not turned off, installed and loaded (loading
/// it on the first call). Whether the model uses it is the model's choice.
pub fn available() -> bool {
    !settings().disabled && runtime().is_some()
}

fn runtime() -> Option<&'static Mutex<Runtime>> {
    RUNTIME.get_or_init(|| load().map(Mutex::new)).as_ref()
}

/// The spin count that suits oneDNN's OpenMP runtime beside rayon's pool:
/// set `GOMP_SPINCOUNT` to it (or choose your own, or `OMP_WAIT_POLICY`)
/// before oneDNN is first loaded, and before any other thread starts,
/// since libgomp reads the environment once when it loads and setting it
/// races with C code reading it on another thread. By default each worker
/// spins for 300 000 pauses after every call, on the core that rayon's
/// worker needs for the element-wise work between the convolutions
/// (BENCHMARKS.md, "Kernels and profiles"). This crate never sets it; the
/// `ramdepth` binary does, first thing in `main`.
pub const RECOMMENDED_GOMP_SPINCOUNT: &str = "10000";

/// The library files tried, in order: the configured one if there is one
/// (and no other), else oneDNN 3.x and 2.x by their sonames.
fn candidates() -> Vec<std::ffi::OsString> {
    match &settings().library {
        Some(path) => vec![path.clone().into_os_string()],
        None => ["libdnnl.so.3", "libdnnl.so.2"].map(Into::into).to_vec(),
    }
}

fn load() -> Option<Runtime> {
    candidates().into_iter().find_map(|name| load_from(&name))
}

fn load_from(name: &std::ffi::OsStr) -> Option<Runtime> {
    // SAFETY: loading runs the library's initialisers (oneDNN's and its
    // OpenMP runtime's), which have no preconditions.
    let library = unsafe { libloading::Library::new(name) }.ok()?;
    unsafe {
        // SAFETY: these functions have the same signatures in 2.x and 3.x;
        // the version decides which other set is looked up.
        let api = Api::load(&library).ok()?;
        let version = &*(api.dnnl_version)();
        let (flavor, enums) = match version.major {
            2 => (Flavor::V2(Api2::load(&library).ok()?), &ENUMS_2),
            3 => (Flavor::V3(Api3::load(&library).ok()?), &ENUMS_3),
            _ => return None,
        };
        let mut engine = std::ptr::null_mut();
        if (api.dnnl_engine_create)(&mut engine, ENGINE_CPU, 0) != SUCCESS {
            return None;
        }
        let mut stream = std::ptr::null_mut();
        if (api.dnnl_stream_create)(&mut stream, engine, STREAM_DEFAULT) != SUCCESS {
            return None;
        }
        // oneDNN's OpenMP runtime, a dependency of the library: found through it.
        type SetThreads = unsafe extern "C" fn(c_int);
        type GetThreads = unsafe extern "C" fn() -> c_int;
        let omp_set_num_threads = library.get::<SetThreads>(b"omp_set_num_threads\0").ok().map(|f| *f);
        let max_threads = library.get::<GetThreads>(b"omp_get_max_threads\0").ok().map_or(1, |f| f());
        let rt =
            Runtime { api, flavor, enums, engine, stream, plans: HashMap::new(), omp_set_num_threads, max_threads, scratch: Vec::new(), _library: library };
        // The ABI facts a wrong library could break: a plain 2×3×4×5 f32
        // tensor must take 480 bytes.
        (rt.plain(&[2, 3, 4, 5], TAG_ABCD)?.1 == 480).then_some(rt)
    }
}

fn dims(v: &[usize]) -> Dims {
    let mut d = [0i64; 12];
    for (d, &v) in d.iter_mut().zip(v) {
        *d = v as i64;
    }
    d
}

fn check(status: Status) -> Option<()> {
    (status == SUCCESS).then_some(())
}

impl Runtime {
    /// A memory descriptor of `shape` with `tag`, and its size in bytes.
    fn plain(&self, shape: &[usize], tag: c_int) -> Option<(Desc, usize)> {
        let (n, d) = (shape.len() as c_int, dims(shape));
        let md = unsafe {
            match &self.flavor {
                Flavor::V2(api) => {
                    let mut md = Box::new(MemoryDesc([0; MEMORY_DESC_BYTES]));
                    check((api.dnnl_memory_desc_init_by_tag)(&mut *md, n, d.as_ptr(), F32, tag))?;
                    Desc::V2(md)
                }
                Flavor::V3(api) => {
                    let mut handle = std::ptr::null_mut();
                    check((api.dnnl_memory_desc_create_with_tag)(&mut handle, n, d.as_ptr(), F32, tag))?;
                    Desc::V3 { handle, api: *api }
                }
            }
        };
        let bytes = unsafe { (self.api.dnnl_memory_desc_get_size)(md.ptr()) };
        Some((md, bytes))
    }

    /// The attributes of a convolution: `activation` as its post-op, after
    /// a sum with the output buffer's contents if `accumulate` (null for
    /// neither); the caller destroys them.
    fn attributes(&self, activation: Activation, accumulate: bool) -> Option<Handle> {
        let api = &self.api;
        let algorithm = activation.algorithm(self.enums);
        let mut attr = std::ptr::null_mut();
        if algorithm.is_none() && !accumulate {
            return Some(attr);
        }
        unsafe {
            check((api.dnnl_primitive_attr_create)(&mut attr))?;
            let mut ops = std::ptr::null_mut();
            let made = check((api.dnnl_post_ops_create)(&mut ops)).and_then(|()| {
                let (sum, eltwise) = match &self.flavor {
                    Flavor::V2(v2) => (
                        accumulate.then(|| (v2.dnnl_post_ops_append_sum)(ops, 1.0)),
                        algorithm.map(|a| (v2.dnnl_post_ops_append_eltwise)(ops, 1.0, a, 0.0, 0.0)),
                    ),
                    // The sum's zero point 0, its type the output's (undef).
                    Flavor::V3(v3) => (
                        accumulate.then(|| (v3.dnnl_post_ops_append_sum)(ops, 1.0, 0, 0)),
                        algorithm.map(|a| (v3.dnnl_post_ops_append_eltwise)(ops, a, 0.0, 0.0)),
                    ),
                };
                let set = sum
                    .map_or(Some(()), check)
                    .and_then(|()| eltwise.map_or(Some(()), check))
                    .and_then(|()| check((api.dnnl_primitive_attr_set_post_ops)(attr, ops)));
                (api.dnnl_post_ops_destroy)(ops);
                set
            });
            if made.is_none() {
                (api.dnnl_primitive_attr_destroy)(attr);
                return None;
            }
        }
        Some(attr)
    }

    /// A convolution's primitive descriptor (None if oneDNN has no kernel
    /// for it): `kind` says which, `hint` is the forward of a backward.
    fn convolution(&self, kind: Pass, mds: &ConvDescs, g: &ConvDims, hint: Handle, activation: Activation, accumulate: bool) -> Option<Handle> {
        let attr = self.attributes(activation, accumulate)?;
        let (x, w, b, y) = (mds.x.ptr(), mds.w.ptr(), mds.b.ptr(), mds.y.ptr());
        let [st, di, l, r] = [g.strides.as_ptr(), g.dilates.as_ptr(), g.left.as_ptr(), g.right.as_ptr()];
        let mut pd = std::ptr::null_mut();
        let status = unsafe {
            match &self.flavor {
                Flavor::V2(v2) => {
                    let mut desc = Box::new(OpDesc([0; OP_DESC_BYTES]));
                    let d = &mut *desc;
                    let init = match kind {
                        Pass::Forward(prop) => (v2.dnnl_dilated_convolution_forward_desc_init)(d, prop, CONVOLUTION_DIRECT, x, w, b, y, st, di, l, r),
                        Pass::BackwardData => (v2.dnnl_dilated_convolution_backward_data_desc_init)(d, CONVOLUTION_DIRECT, x, w, y, st, di, l, r),
                        Pass::BackwardWeights => (v2.dnnl_dilated_convolution_backward_weights_desc_init)(d, CONVOLUTION_DIRECT, x, w, b, y, st, di, l, r),
                    };
                    if init == SUCCESS {
                        (v2.dnnl_primitive_desc_create)(&mut pd, &*desc as *const OpDesc as *const c_void, attr, self.engine, hint)
                    } else {
                        init
                    }
                }
                Flavor::V3(v3) => match kind {
                    Pass::Forward(prop) => {
                        (v3.dnnl_convolution_forward_primitive_desc_create)(&mut pd, self.engine, prop, CONVOLUTION_DIRECT, x, w, b, y, st, di, l, r, attr)
                    }
                    Pass::BackwardData => {
                        (v3.dnnl_convolution_backward_data_primitive_desc_create)(&mut pd, self.engine, CONVOLUTION_DIRECT, x, w, y, st, di, l, r, hint, attr)
                    }
                    Pass::BackwardWeights => (v3.dnnl_convolution_backward_weights_primitive_desc_create)(
                        &mut pd,
                        self.engine,
                        CONVOLUTION_DIRECT,
                        x,
                        w,
                        b,
                        y,
                        st,
                        di,
                        l,
                        r,
                        hint,
                        attr,
                    ),
                },
            }
        };
        if !attr.is_null() {
            unsafe { (self.api.dnnl_primitive_attr_destroy)(attr) };
        }
        check(status)?;
        Some(pd)
    }

    /// An argument of primitive descriptor `pd`, with a reorder from (input)
    /// or to (output) the plain layout `user` where they differ.
    fn argument(&self, pd: Handle, query: c_int, id: c_int, user: Desc, input: bool) -> Option<Argument> {
        unsafe {
            let inner_ptr = (self.api.dnnl_primitive_desc_query_md)(pd, query, 0);
            if inner_ptr.is_null() {
                return None;
            }
            let inner = Desc::copy_of(inner_ptr, &self.flavor)?;
            let inner_bytes = (self.api.dnnl_memory_desc_get_size)(inner.ptr());
            let reorder = if (self.api.dnnl_memory_desc_equal)(user.ptr(), inner.ptr()) != 0 {
                None
            } else {
                let (from, to) = if input { (&user, &inner) } else { (&inner, &user) };
                let mut rpd = std::ptr::null_mut();
                check((self.api.dnnl_reorder_primitive_desc_create)(&mut rpd, from.ptr(), self.engine, to.ptr(), self.engine, std::ptr::null_mut()))?;
                let primitive = self.primitive(rpd);
                (self.api.dnnl_primitive_desc_destroy)(rpd);
                Some(primitive?)
            };
            Some(Argument { id, user, inner, reorder, inner_bytes })
        }
    }

    fn primitive(&self, pd: Handle) -> Option<Handle> {
        let mut p = std::ptr::null_mut();
        unsafe { check((self.api.dnnl_primitive_create)(&mut p, pd))? };
        Some(p)
    }

    /// A step of primitive descriptor `pd`: its inputs and outputs as
    /// (query, argument, plain layout); query 0 marks the bias, always plain.
    fn step(&self, pd: Handle, inputs: &[(c_int, c_int, &Desc)], outputs: &[(c_int, c_int, &Desc)]) -> Option<Step> {
        let arg = |&(query, id, user): &(c_int, c_int, &Desc), input| match query {
            0 => Some(Argument { id, user: user.clone(), inner: user.clone(), reorder: None, inner_bytes: 0 }),
            _ => self.argument(pd, query, id, user.clone(), input),
        };
        Some(Step {
            primitive: self.primitive(pd)?,
            inputs: inputs.iter().map(|a| arg(a, true)).collect::<Option<_>>()?,
            outputs: outputs.iter().map(|a| arg(a, false)).collect::<Option<_>>()?,
            prefill: None,
        })
    }

    /// The primitives of `g` (training: with the two backward ones), or
    /// None where oneDNN lacks a kernel.
    fn plan(&self, g: &Geometry, mode: Mode) -> Option<Plan> {
        let (training, activation, [input, output], accumulate) = match mode {
            Mode::Training(a, accumulate) => (true, a, [Layout::Nchw; 2], accumulate),
            Mode::Inference(a, layouts, accumulate) => (false, a, layouts, accumulate),
        };
        let enums = self.enums;
        let plain = |shape: &[usize], tag| self.plain(shape, tag).map(|(md, _)| md);
        let (x, w, y) = (plain(&g.input, input.tag(enums))?, plain(&g.weight, TAG_ABCD)?, plain(&g.output(), output.tag(enums))?);
        let b = plain(&[g.weight[0]], TAG_A)?;
        // oneDNN picks the layouts of its kernels (`any`); the bias stays plain.
        let any = ConvDescs { x: plain(&g.input, TAG_ANY)?, w: plain(&g.weight, TAG_ANY)?, b: b.clone(), y: plain(&g.output(), TAG_ANY)? };
        let dims_of = ConvDims {
            strides: dims(&g.stride),
            // oneDNN counts dilation from 0 (no gaps).
            dilates: dims(&g.dilation.map(|d| d - 1)),
            left: dims(&[g.padding[0].0, g.padding[1].0]),
            right: dims(&[g.padding[0].1, g.padding[1].1]),
        };
        let api = &self.api;
        let prop = if training { FORWARD_TRAINING } else { FORWARD_INFERENCE };
        let fpd = self.convolution(Pass::Forward(prop), &any, &dims_of, std::ptr::null_mut(), activation, accumulate)?;
        let result = (|| {
            let mut forward = self.step(fpd, &[(QUERY_SRC, ARG_SRC, &x), (QUERY_WEIGHTS, ARG_WEIGHTS, &w), (0, ARG_BIAS, &b)], &[(QUERY_DST, ARG_DST, &y)])?;
            // The sum reads the kernel's own output buffer. Inference keeps
            // it the caller's (its loop reuses that buffer); training fills
            // the kernel's layout from the caller's buffer first.
            if accumulate && forward.outputs[0].reorder.is_some() {
                forward.prefill = if training { self.argument(fpd, QUERY_DST, ARG_DST, y.clone(), true).and_then(|a| a.reorder) } else { None };
                if forward.prefill.is_none() {
                    unsafe { self.destroy_step(forward) };
                    return None;
                }
            }
            if !training {
                return Some(Plan { forward, backward_data: None, backward_weights: None });
            }
            let backward = |kind, inputs: &[_], outputs: &[_]| {
                let pd = self.convolution(kind, &any, &dims_of, fpd, Activation::Identity, false)?;
                let step = self.step(pd, inputs, outputs);
                unsafe { (api.dnnl_primitive_desc_destroy)(pd) };
                step
            };
            let backward_data =
                backward(Pass::BackwardData, &[(QUERY_DIFF_DST, ARG_DIFF_DST, &y), (QUERY_WEIGHTS, ARG_WEIGHTS, &w)], &[(QUERY_DIFF_SRC, ARG_DIFF_SRC, &x)])?;
            let backward_weights = backward(
                Pass::BackwardWeights,
                &[(QUERY_DIFF_DST, ARG_DIFF_DST, &y), (QUERY_SRC, ARG_SRC, &x)],
                &[(QUERY_DIFF_WEIGHTS, ARG_DIFF_WEIGHTS, &w), (0, ARG_DIFF_BIAS, &b)],
            )?;
            Some(Plan { forward, backward_data: Some(backward_data), backward_weights: Some(backward_weights) })
        })();
        unsafe { (api.dnnl_primitive_desc_destroy)(fpd) };
        result
    }

    /// Runs `step` on burn's plain buffers, reordering through the scratch
    /// buffers where oneDNN's layouts differ.
    ///
    /// # Safety
    /// Each pointer must address a buffer of its argument's plain size.
    unsafe fn execute(&mut self, which: impl Fn(&Plan) -> &Step, key: &(Geometry, Mode), inputs: &[*const f32], outputs: &[*mut f32]) {
        let Runtime { api, engine, stream, plans, scratch, .. } = self;
        let step = which(plans[key].as_ref().expect("a plan exists for this geometry"));
        assert!(inputs.len() == step.inputs.len() && outputs.len() == step.outputs.len(), "oneDNN step arity");
        let n = step.inputs.len() + step.outputs.len();
        if scratch.len() < n {
            scratch.resize_with(n, Vec::new);
        }
        let mut memories = Vec::with_capacity(2 * n);
        let mut args = Vec::with_capacity(n);
        let mut after = Vec::new();
        let new_memory = |md: &Desc, ptr: *mut f32, memories: &mut Vec<Handle>| unsafe {
            let mut m = std::ptr::null_mut();
            assert_eq!((api.dnnl_memory_create)(&mut m, md.ptr(), *engine, ptr as Handle), SUCCESS, "oneDNN memory_create");
            memories.push(m);
            m
        };
        let all = step.inputs.iter().zip(inputs.iter().map(|&p| p as *mut f32)).chain(step.outputs.iter().zip(outputs.iter().copied()));
        for (slot, ((arg, ptr), is_input)) in all.zip((0..n).map(|i| i < step.inputs.len())).enumerate() {
            let user = new_memory(&arg.user, ptr, &mut memories);
            let Some(reorder) = arg.reorder else {
                args.push(ExecArg { arg: arg.id, memory: user });
                continue;
            };
            let buffer = &mut scratch[slot];
            let floats = arg.inner_bytes.div_ceil(4) + 16;
            if buffer.len() < floats {
                *buffer = vec![0.0; floats];
            }
            // 64-byte aligned, as oneDNN's kernels prefer.
            let offset = buffer.as_ptr().align_offset(64);
            let inner = new_memory(&arg.inner, unsafe { buffer.as_mut_ptr().add(offset) }, &mut memories);
            args.push(ExecArg { arg: arg.id, memory: inner });
            let (from, to) = if is_input { (user, inner) } else { (inner, user) };
            let pair = [ExecArg { arg: ARG_SRC, memory: from }, ExecArg { arg: ARG_DST, memory: to }];
            if is_input {
                unsafe { assert_eq!((api.dnnl_primitive_execute)(reorder, *stream, 2, pair.as_ptr()), SUCCESS, "oneDNN reorder") };
            } else {
                if let Some(prefill) = step.prefill {
                    // The addend, from the caller's buffer into the kernel's.
                    let back = [ExecArg { arg: ARG_SRC, memory: user }, ExecArg { arg: ARG_DST, memory: inner }];
                    unsafe { assert_eq!((api.dnnl_primitive_execute)(prefill, *stream, 2, back.as_ptr()), SUCCESS, "oneDNN reorder") };
                }
                after.push((reorder, pair));
            }
        }
        unsafe {
            assert_eq!((api.dnnl_primitive_execute)(step.primitive, *stream, args.len() as c_int, args.as_ptr()), SUCCESS, "oneDNN convolution");
            for (reorder, pair) in &after {
                assert_eq!((api.dnnl_primitive_execute)(*reorder, *stream, 2, pair.as_ptr()), SUCCESS, "oneDNN reorder");
            }
            assert_eq!((api.dnnl_stream_wait)(*stream), SUCCESS, "oneDNN stream_wait");
            for m in memories {
                (api.dnnl_memory_destroy)(m);
            }
        }
    }
}

/// Convolutions below this many FLOPs run on one thread (see `with_plan`).
const SERIAL_BELOW_FLOPS: f64 = 100e6;

/// The plans kept: a model has a few dozen geometries per input size.
const MAX_PLANS: usize = 512;

/// Runs `f` with the runtime, its plan for `key` made first; None where
/// oneDNN is not loaded or has no kernel for the geometry.
fn with_plan<R>(g: &Geometry, mode: Mode, f: impl FnOnce(&mut Runtime, &(Geometry, Mode)) -> R) -> Option<R> {
    if !g.valid() {
        return None;
    }
    let mut rt = runtime()?.lock().unwrap_or_else(|e| e.into_inner());
    // Small convolutions on one thread: OpenMP's fork and join, and its
    // worker spinning afterwards beside rayon's, cost more than the second
    // core gains (BENCHMARKS.md, "Kernels and profiles"). The count is set
    // before planning too, as oneDNN splits its work when planning.
    if let Some(set) = rt.omp_set_num_threads {
        let threads = if g.flops() < SERIAL_BELOW_FLOPS { 1 } else { rt.max_threads };
        unsafe { set(threads) };
    }
    let key = (*g, mode);
    if !rt.plans.contains_key(&key) {
        if rt.plans.len() >= MAX_PLANS {
            rt.clear_plans();
        }
        let plan = rt.plan(g, mode);
        rt.plans.insert(key, plan);
    }
    rt.plans[&key].as_ref()?;
    Some(f(&mut rt, &key))
}

impl Runtime {
    fn clear_plans(&mut self) {
        let plans: Vec<Plan> = self.plans.drain().filter_map(|(_, plan)| plan).collect();
        for plan in plans {
            for step in [Some(plan.forward), plan.backward_data, plan.backward_weights].into_iter().flatten() {
                unsafe { self.destroy_step(step) };
            }
        }
    }

    /// # Safety
    /// `step`'s primitives must not be used again.
    unsafe fn destroy_step(&self, step: Step) {
        let reorders = step.inputs.iter().chain(&step.outputs).filter_map(|a| a.reorder).chain(step.prefill);
        for p in reorders.chain([step.primitive]) {
            unsafe { (self.api.dnnl_primitive_destroy)(p) };
        }
    }
}

fn check_len(what: &str, data: &[f32], shape: [usize; 4]) {
    assert_eq!(data.len(), shape.iter().product::<usize>(), "oneDNN convolution: {what} of shape {shape:?}");
}

/// The convolution of NCHW `x` with `weight` plus `bias` (zeros where None).
/// None where oneDNN is not loaded or lacks a kernel.
pub fn forward(g: &Geometry, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Option<Vec<f32>> {
    forward_in(g, x, weight, bias, Mode::Inference(Activation::Identity, [Layout::Nchw; 2], false))
}

/// How a training forward ends: `activation` inside oneDNN's kernel, after
/// adding an addend of the output's shape if `accumulate` (oneDNN's sum
/// post-op). The backward of a forward asks for its plan by the same value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Epilogue {
    pub activation: Activation,
    pub accumulate: bool,
}

/// Whether oneDNN has an inference kernel for `g` with these layouts,
/// activation and accumulation; the plan is made and kept for the calls
/// to come. False where oneDNN is not loaded.
pub fn plans_inference(g: &Geometry, input: Layout, activation: Activation, output: Layout, accumulate: bool) -> bool {
    with_plan(g, Mode::Inference(activation, [input, output], accumulate), |_, _| ()).is_some()
}

/// The training forward, followed by `addend` (where given) and
/// `activation` inside oneDNN's kernel; it plans the two backwards too
/// ([`backward_data`], [`backward_weights`] with the same [`Epilogue`]),
/// which oneDNN may give other layouts.
pub fn forward_training(g: &Geometry, x: &[f32], weight: &[f32], bias: &[f32], activation: Activation, addend: Option<&[f32]>) -> Option<Vec<f32>> {
    let mode = Mode::Training(activation, addend.is_some());
    match addend {
        None => forward_in(g, x, weight, Some(bias), mode),
        Some(a) => {
            check_len("addend", a, g.output());
            let mut out = a.to_vec();
            forward_into_mode(g, x, weight, bias, &mut out, mode)?;
            Some(out)
        }
    }
}

/// The inference forward followed by `activation`, which oneDNN applies
/// inside its kernel. None where oneDNN is not loaded or lacks a kernel.
pub fn forward_activated(g: &Geometry, x: &[f32], weight: &[f32], bias: Option<&[f32]>, activation: Activation) -> Option<Vec<f32>> {
    forward_in(g, x, weight, bias, Mode::Inference(activation, [Layout::Nchw; 2], false))
}

/// [`forward_activated`] with the input and the output in the given
/// layouts (the weight stays `[C_out, C_in, k_h, k_w]`).
pub fn forward_in_layouts(
    g: &Geometry,
    x: &[f32],
    input: Layout,
    weight: &[f32],
    bias: Option<&[f32]>,
    activation: Activation,
    output: Layout,
) -> Option<Vec<f32>> {
    forward_in(g, x, weight, bias, Mode::Inference(activation, [input, output], false))
}

/// [`forward_in_layouts`] into the caller's buffer `out` (of the output's
/// size), so that a loop of convolutions reuses its maps instead of
/// touching fresh memory on every call. With `accumulate` the convolution
/// adds to what `out` holds before `activation` (oneDNN's sum post-op): a
/// convolution over a channel concatenation whose other part's response is
/// already there. None (and `out` untouched) where oneDNN does not take it,
/// or, accumulating, would need a layout of its own for the output.
#[allow(clippy::too_many_arguments)]
pub fn forward_into(
    g: &Geometry,
    x: &[f32],
    input: Layout,
    weight: &[f32],
    bias: &[f32],
    activation: Activation,
    output: Layout,
    out: &mut [f32],
    accumulate: bool,
) -> Option<()> {
    forward_into_mode(g, x, weight, bias, out, Mode::Inference(activation, [input, output], accumulate))
}

fn forward_into_mode(g: &Geometry, x: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32], mode: Mode) -> Option<()> {
    check_len("input", x, g.input);
    check_len("weight", weight, g.weight);
    check_len("output", out, g.output());
    assert_eq!(bias.len(), g.weight[0], "oneDNN convolution: bias length");
    with_plan(g, mode, |rt, key| unsafe {
        rt.execute(|p| &p.forward, key, &[x.as_ptr(), weight.as_ptr(), bias.as_ptr()], &[out.as_mut_ptr()]);
    })
}

/// The forward into a fresh buffer, with zeros where `bias` is None.
fn forward_in(g: &Geometry, x: &[f32], weight: &[f32], bias: Option<&[f32]>, mode: Mode) -> Option<Vec<f32>> {
    let zeros;
    let bias = match bias {
        Some(b) => b,
        None => {
            zeros = vec![0.0; g.weight[0]];
            &zeros
        }
    };
    check_len("input", x, g.input);
    check_len("weight", weight, g.weight);
    assert_eq!(bias.len(), g.weight[0], "oneDNN convolution: bias length");
    assert!(!matches!(mode, Mode::Inference(_, _, true)), "an accumulating forward reads its output buffer");
    written(g.output().iter().product(), |out| {
        with_plan(g, mode, |rt, key| unsafe { rt.execute(|p| &p.forward, key, &[x.as_ptr(), weight.as_ptr(), bias.as_ptr()], &[out]) })
    })
}

/// A buffer of `n` values that `fill` writes in full (a primitive's whole
/// output), or None with `fill`: not zeroed first, which for a reused heap
/// block is a memset of its own.
fn written(n: usize, fill: impl FnOnce(*mut f32) -> Option<()>) -> Option<Vec<f32>> {
    let mut v = Vec::<f32>::with_capacity(n);
    fill(v.spare_capacity_mut().as_mut_ptr().cast())?;
    // SAFETY: `fill` initialised all n values.
    unsafe { v.set_len(n) };
    Some(v)
}

/// dX of the convolution from dY (`[B, C_out, H_out, W_out]`, the gradient
/// before the activation), with the plan of [`forward_training`] with
/// `epilogue`.
pub fn backward_data(g: &Geometry, epilogue: Epilogue, dy: &[f32], weight: &[f32]) -> Option<Vec<f32>> {
    check_len("output gradient", dy, g.output());
    check_len("weight", weight, g.weight);
    written(g.input.iter().product(), |dx| {
        with_plan(g, Mode::Training(epilogue.activation, epilogue.accumulate), |rt, key| unsafe {
            rt.execute(|p| p.backward_data.as_ref().expect("a training plan"), key, &[dy.as_ptr(), weight.as_ptr()], &[dx]);
        })
    })
}

/// (dW, d bias) of the convolution from dY and its input, as [`backward_data`].
pub fn backward_weights(g: &Geometry, epilogue: Epilogue, dy: &[f32], x: &[f32]) -> Option<(Vec<f32>, Vec<f32>)> {
    check_len("output gradient", dy, g.output());
    check_len("input", x, g.input);
    let mut db = vec![0f32; g.weight[0]];
    let dw = written(g.weight.iter().product(), |dw| {
        with_plan(g, Mode::Training(epilogue.activation, epilogue.accumulate), |rt, key| unsafe {
            rt.execute(|p| p.backward_weights.as_ref().expect("a training plan"), key, &[dy.as_ptr(), x.as_ptr()], &[dw, db.as_mut_ptr()]);
        })
    })?;
    Some((dw, db))
}
