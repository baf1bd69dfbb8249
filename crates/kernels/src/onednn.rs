//! oneDNN's convolutions, loaded at run time where `libdnnl.so.2` is
//! installed (Debian/Ubuntu: `apt-get install libdnnl2`, or any oneDNN
//! 2.x).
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
//! This targets the oneDNN 2.x C API (its ABI is stable within a major
//! version); the struct sizes below are its `dnnl_types.h`'s.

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

// Enumerations of oneDNN 2.x (`dnnl_types.h`).
const SUCCESS: Status = 0;
const ENGINE_CPU: c_int = 1;
const STREAM_DEFAULT: u32 = 1;
const F32: c_int = 3;
const TAG_ANY: c_int = 1;
const TAG_A: c_int = 2;
const TAG_ABCD: c_int = 5;
/// `dnnl_acdb`, also called `nhwc`.
const TAG_NHWC: c_int = 20;
const FORWARD_TRAINING: c_int = 64;
const FORWARD_INFERENCE: c_int = 96;
const CONVOLUTION_DIRECT: c_int = 1;
const ELTWISE_RELU: c_int = 0x1f;
const ELTWISE_TANH: c_int = 0x2f;
const ELTWISE_LOGISTIC: c_int = 0xaf;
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

/// The library's functions, looked up once.
macro_rules! api {
    ($($name:ident: fn($($arg:ty),*) -> $ret:ty;)*) => {
        #[allow(non_snake_case)]
        struct Api {
            $($name: unsafe extern "C" fn($($arg),*) -> $ret,)*
            _library: libloading::Library,
        }

        impl Api {
            /// # Safety
            /// `library` must be oneDNN 2.x, whose functions have these signatures.
            unsafe fn load(library: libloading::Library) -> Result<Self, libloading::Error> {
                unsafe {
                    Ok(Self {
                        $($name: *library.get(concat!(stringify!($name), "\0").as_bytes())?,)*
                        _library: library,
                    })
                }
            }
        }
    };
}

api! {
    dnnl_version: fn() -> *const Version;
    dnnl_engine_create: fn(*mut Handle, c_int, usize) -> Status;
    dnnl_stream_create: fn(*mut Handle, Handle, u32) -> Status;
    dnnl_memory_desc_init_by_tag: fn(*mut MemoryDesc, c_int, *const i64, c_int, c_int) -> Status;
    dnnl_memory_desc_equal: fn(*const MemoryDesc, *const MemoryDesc) -> c_int;
    dnnl_memory_desc_get_size: fn(*const MemoryDesc) -> usize;
    dnnl_dilated_convolution_forward_desc_init: fn(
        *mut OpDesc, c_int, c_int, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc,
        *const i64, *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_dilated_convolution_backward_data_desc_init: fn(
        *mut OpDesc, c_int, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const i64, *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_dilated_convolution_backward_weights_desc_init: fn(
        *mut OpDesc, c_int, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc,
        *const i64, *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_primitive_desc_create: fn(*mut Handle, *const c_void, Handle, Handle, Handle) -> Status;
    dnnl_primitive_attr_create: fn(*mut Handle) -> Status;
    dnnl_primitive_attr_destroy: fn(Handle) -> Status;
    dnnl_primitive_attr_set_post_ops: fn(Handle, Handle) -> Status;
    dnnl_post_ops_create: fn(*mut Handle) -> Status;
    dnnl_post_ops_destroy: fn(Handle) -> Status;
    dnnl_post_ops_append_eltwise: fn(Handle, f32, c_int, f32, f32) -> Status;
    dnnl_post_ops_append_sum: fn(Handle, f32) -> Status;
    dnnl_primitive_desc_query_md: fn(Handle, c_int, c_int) -> *const MemoryDesc;
    dnnl_primitive_desc_destroy: fn(Handle) -> Status;
    dnnl_primitive_create: fn(*mut Handle, Handle) -> Status;
    dnnl_primitive_destroy: fn(Handle) -> Status;
    dnnl_reorder_primitive_desc_create: fn(*mut Handle, *const MemoryDesc, Handle, *const MemoryDesc, Handle, Handle) -> Status;
    dnnl_memory_create: fn(*mut Handle, *const MemoryDesc, Handle, Handle) -> Status;
    dnnl_memory_destroy: fn(Handle) -> Status;
    dnnl_primitive_execute: fn(Handle, Handle, c_int, *const ExecArg) -> Status;
    dnnl_stream_wait: fn(Handle) -> Status;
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

    fn algorithm(self) -> Option<c_int> {
        match self {
            Activation::Identity => None,
            Activation::Relu => Some(ELTWISE_RELU),
            Activation::Sigmoid => Some(ELTWISE_LOGISTIC),
            Activation::Tanh => Some(ELTWISE_TANH),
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
    fn tag(self) -> c_int {
        match self {
            Layout::Nchw => TAG_ABCD,
            Layout::Nhwc => TAG_NHWC,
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
    user: MemoryDesc,
    inner: MemoryDesc,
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

struct Runtime {
    api: Api,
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
}

// SAFETY: oneDNN's engine, stream and primitives may be used from any
// thread; the mutex around the runtime serialises every use of them.
unsafe impl Send for Runtime {}

static RUNTIME: OnceLock<Option<Mutex<Runtime>>> = OnceLock::new();

/// Why oneDNN is not in use, if it is not (for `ramdepth bench` and the docs).
pub fn status() -> String {
    match runtime() {
        Some(rt) => {
            let rt = rt.lock().unwrap_or_else(|e| e.into_inner());
            // SAFETY: the library's own static version record.
            let v = unsafe { &*(rt.api.dnnl_version)() };
            format!("oneDNN {}.{}.{}", v.major, v.minor, v.patch)
        }
        None => "oneDNN not found (libdnnl.so.2); the model's own convolutions".into(),
    }
}

/// Whether oneDNN is installed and loaded (loading it on the first call).
/// Whether the model uses it is the model's choice, not this crate's.
pub fn available() -> bool {
    runtime().is_some()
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

fn load() -> Option<Runtime> {
    // SAFETY: loading runs the library's initialisers (oneDNN's and its
    // OpenMP runtime's), which have no preconditions.
    let library = unsafe { libloading::Library::new("libdnnl.so.2") }.ok()?;
    // SAFETY: a library named libdnnl.so.2 is oneDNN 2.x (checked below).
    let api = unsafe { Api::load(library) }.ok()?;
    unsafe {
        let version = &*(api.dnnl_version)();
        if version.major != 2 {
            return None;
        }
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
        let omp_set_num_threads = api._library.get::<SetThreads>(b"omp_set_num_threads\0").ok().map(|f| *f);
        let max_threads = api._library.get::<GetThreads>(b"omp_get_max_threads\0").ok().map_or(1, |f| f());
        let rt = Runtime { api, engine, stream, plans: HashMap::new(), omp_set_num_threads, max_threads, scratch: Vec::new() };
        // The memory-descriptor size is the one ABI fact a wrong library
        // could break: a plain 2×3×4×5 f32 tensor must take 480 bytes.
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
    fn plain(&self, shape: &[usize], tag: c_int) -> Option<(MemoryDesc, usize)> {
        let mut md = MemoryDesc([0; MEMORY_DESC_BYTES]);
        unsafe {
            check((self.api.dnnl_memory_desc_init_by_tag)(&mut md, shape.len() as c_int, dims(shape).as_ptr(), F32, tag))?;
            Some((md, (self.api.dnnl_memory_desc_get_size)(&md)))
        }
    }

    /// The primitive descriptor of `desc` (None if oneDNN has no kernel for
    /// it), with `activation` as its post-op, after a sum with the output
    /// buffer's contents if `accumulate`.
    fn primitive_desc(&self, desc: &OpDesc, hint: Handle, activation: Activation, accumulate: bool) -> Option<Handle> {
        let api = &self.api;
        let mut pd = std::ptr::null_mut();
        unsafe {
            let mut attr = std::ptr::null_mut();
            if activation.algorithm().is_some() || accumulate {
                check((api.dnnl_primitive_attr_create)(&mut attr))?;
                let mut ops = std::ptr::null_mut();
                let made = check((api.dnnl_post_ops_create)(&mut ops)).and_then(|()| {
                    let sum = if accumulate { check((api.dnnl_post_ops_append_sum)(ops, 1.0)) } else { Some(()) };
                    let eltwise = |algorithm| check((api.dnnl_post_ops_append_eltwise)(ops, 1.0, algorithm, 0.0, 0.0));
                    let set = sum
                        .and_then(|()| activation.algorithm().map_or(Some(()), eltwise))
                        .and_then(|()| check((api.dnnl_primitive_attr_set_post_ops)(attr, ops)));
                    (api.dnnl_post_ops_destroy)(ops);
                    set
                });
                if made.is_none() {
                    (api.dnnl_primitive_attr_destroy)(attr);
                    return None;
                }
            }
            let status = (api.dnnl_primitive_desc_create)(&mut pd, desc as *const OpDesc as *const c_void, attr, self.engine, hint);
            if !attr.is_null() {
                (api.dnnl_primitive_attr_destroy)(attr);
            }
            check(status)?;
        }
        Some(pd)
    }

    /// An argument of primitive descriptor `pd`, with a reorder from (input)
    /// or to (output) the plain layout `user` where they differ.
    fn argument(&self, pd: Handle, query: c_int, id: c_int, user: MemoryDesc, input: bool) -> Option<Argument> {
        unsafe {
            let inner_ptr = (self.api.dnnl_primitive_desc_query_md)(pd, query, 0);
            if inner_ptr.is_null() {
                return None;
            }
            let inner = *inner_ptr;
            let inner_bytes = (self.api.dnnl_memory_desc_get_size)(&inner);
            let reorder = if (self.api.dnnl_memory_desc_equal)(&user, &inner) != 0 {
                None
            } else {
                let (from, to) = if input { (&user, &inner) } else { (&inner, &user) };
                let mut rpd = std::ptr::null_mut();
                check((self.api.dnnl_reorder_primitive_desc_create)(&mut rpd, from, self.engine, to, self.engine, std::ptr::null_mut()))?;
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
    fn step(&self, pd: Handle, inputs: &[(c_int, c_int, MemoryDesc)], outputs: &[(c_int, c_int, MemoryDesc)]) -> Option<Step> {
        let arg = |&(query, id, user): &(c_int, c_int, MemoryDesc), input| match query {
            0 => Some(Argument { id, user, inner: user, reorder: None, inner_bytes: 0 }),
            _ => self.argument(pd, query, id, user, input),
        };
        Some(Step {
            primitive: self.primitive(pd)?,
            inputs: inputs.iter().map(|a| arg(a, true)).collect::<Option<_>>()?,
            outputs: outputs.iter().map(|a| arg(a, false)).collect::<Option<_>>()?,
            prefill: None,
        })
    }

    /// The primitive descriptor initialised by `init` (a `*_desc_init` call
    /// on the descriptor it is given), with `hint` as its forward.
    fn described(&self, init: impl FnOnce(*mut OpDesc) -> Status, hint: Handle, activation: Activation, accumulate: bool) -> Option<Handle> {
        let mut desc = Box::new(OpDesc([0; OP_DESC_BYTES]));
        check(init(&mut *desc))?;
        self.primitive_desc(&desc, hint, activation, accumulate)
    }

    /// The primitives of `g` (training: with the two backward ones), or
    /// None where oneDNN lacks a kernel.
    fn plan(&self, g: &Geometry, mode: Mode) -> Option<Plan> {
        let (training, activation, [input, output], accumulate) = match mode {
            Mode::Training(a, accumulate) => (true, a, [Layout::Nchw; 2], accumulate),
            Mode::Inference(a, layouts, accumulate) => (false, a, layouts, accumulate),
        };
        let any = |shape: &[usize]| self.plain(shape, TAG_ANY).map(|(md, _)| md);
        let [x, w, y] = [(g.input, input.tag()), (g.weight, TAG_ABCD), (g.output(), output.tag())].map(|(s, tag)| self.plain(&s, tag).map(|(md, _)| md));
        let (x, w, y) = (x?, w?, y?);
        let b = self.plain(&[g.weight[0]], TAG_A)?.0;
        let (xa, wa, ya) = (any(&g.input)?, any(&g.weight)?, any(&g.output())?);
        let strides = dims(&g.stride);
        // oneDNN counts dilation from 0 (no gaps).
        let dilates = dims(&g.dilation.map(|d| d - 1));
        let (pl, pr) = (dims(&[g.padding[0].0, g.padding[1].0]), dims(&[g.padding[0].1, g.padding[1].1]));
        let [st, di, l, r] = [strides.as_ptr(), dilates.as_ptr(), pl.as_ptr(), pr.as_ptr()];
        let api = &self.api;
        let prop = if training { FORWARD_TRAINING } else { FORWARD_INFERENCE };
        let fpd = self.described(
            |d| unsafe { (api.dnnl_dilated_convolution_forward_desc_init)(d, prop, CONVOLUTION_DIRECT, &xa, &wa, &b, &ya, st, di, l, r) },
            std::ptr::null_mut(),
            activation,
            accumulate,
        )?;
        let result = (|| {
            let mut forward = self.step(fpd, &[(QUERY_SRC, ARG_SRC, x), (QUERY_WEIGHTS, ARG_WEIGHTS, w), (0, ARG_BIAS, b)], &[(QUERY_DST, ARG_DST, y)])?;
            // The sum reads the kernel's own output buffer. Inference keeps
            // it the caller's (its loop reuses that buffer); training fills
            // the kernel's layout from the caller's buffer first.
            if accumulate && forward.outputs[0].reorder.is_some() {
                forward.prefill = if training { self.argument(fpd, QUERY_DST, ARG_DST, y, true).and_then(|a| a.reorder) } else { None };
                if forward.prefill.is_none() {
                    unsafe { self.destroy_step(forward) };
                    return None;
                }
            }
            if !training {
                return Some(Plan { forward, backward_data: None, backward_weights: None });
            }
            let backward = |init: &dyn Fn(*mut OpDesc) -> Status, inputs: &[_], outputs: &[_]| {
                let pd = self.described(init, fpd, Activation::Identity, false)?;
                let step = self.step(pd, inputs, outputs);
                unsafe { (api.dnnl_primitive_desc_destroy)(pd) };
                step
            };
            let backward_data = backward(
                &|d| unsafe { (api.dnnl_dilated_convolution_backward_data_desc_init)(d, CONVOLUTION_DIRECT, &xa, &wa, &ya, st, di, l, r) },
                &[(QUERY_DIFF_DST, ARG_DIFF_DST, y), (QUERY_WEIGHTS, ARG_WEIGHTS, w)],
                &[(QUERY_DIFF_SRC, ARG_DIFF_SRC, x)],
            )?;
            let backward_weights = backward(
                &|d| unsafe { (api.dnnl_dilated_convolution_backward_weights_desc_init)(d, CONVOLUTION_DIRECT, &xa, &wa, &b, &ya, st, di, l, r) },
                &[(QUERY_DIFF_DST, ARG_DIFF_DST, y), (QUERY_SRC, ARG_SRC, x)],
                &[(QUERY_DIFF_WEIGHTS, ARG_DIFF_WEIGHTS, w), (0, ARG_DIFF_BIAS, b)],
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
        let new_memory = |md: &MemoryDesc, ptr: *mut f32, memories: &mut Vec<Handle>| unsafe {
            let mut m = std::ptr::null_mut();
            assert_eq!((api.dnnl_memory_create)(&mut m, md, *engine, ptr as Handle), SUCCESS, "oneDNN memory_create");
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
