//! The oneDNN backend: Debian's `libdnnl` 2.6 loaded at run time, running
//! the convolutions (forward, backward-data, backward-weights) and the
//! linear layers' matrix products in bf16 on the CPU's AMX or AVX-512-BF16
//! units (f32 accumulation, f32 outputs), or in f32.
//!
//! Every tensor at a layer's boundary stays f32 NCHW (or row-major), and
//! the parameters, their gradients, Adam's state and every loss stay f32:
//! a primitive's inputs are converted (reordered) into the layout and type
//! it asks for (`format_tag::any`) and its outputs reordered back.
//!
//! The library is opened on first use; a machine without it builds and runs
//! on faer. [`select_backend`] picks the backend for the process (the
//! environment variables `NN_BACKEND` = `auto | faer | onednn` and
//! `NN_PRECISION` = `bf16 | f32` override what the caller asks for), and
//! [`kernels`] names the oneDNN implementations the primitives got.
//!
//! Threads: Debian's oneDNN runs on OpenMP. Each execution sets OpenMP's
//! thread count to [`crate::threads`] first, and the library is opened with
//! `OMP_WAIT_POLICY=passive` unless the environment says otherwise, so idle
//! OpenMP threads sleep instead of spinning beside faer's and rayon's.

pub(crate) mod conv;
mod ffi;
pub(crate) mod matmul;

pub(crate) use conv::{ConvInfer, ConvSrc, ConvTrain};
pub(crate) use matmul::LinearPlan;

use ffi::{Api, ExecArg, MemoryDesc};
use std::collections::BTreeSet;
use std::ffi::{CStr, c_int, c_void};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Mutex, OnceLock};

/// Which code runs the layers that carry the FLOPs (convolutions, linear
/// layers). Everything else (normalisation, activations, losses, Adam) is
/// this crate's own on both.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// faer and this crate's kernels: portable f32, the reference.
    Faer,
    /// oneDNN 2.6 (`libdnnl.so.2`).
    OneDnn,
}

/// The arithmetic of the oneDNN primitives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// f32 throughout.
    F32,
    /// bf16 inputs and weights, f32 accumulation and outputs.
    Bf16,
}

/// What a caller asks [`select_backend`] for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendRequest {
    /// oneDNN when the library loads, else faer.
    Auto,
    /// faer.
    Faer,
    /// oneDNN, or an error.
    OneDnn,
}

impl std::str::FromStr for BackendRequest {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(BackendRequest::Auto),
            "faer" => Ok(BackendRequest::Faer),
            "onednn" => Ok(BackendRequest::OneDnn),
            _ => Err(format!("unknown backend {s:?} (auto | faer | onednn)")),
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!("unknown precision {s:?} (bf16 | f32)")),
        }
    }
}

impl Backend {
    /// `"faer"` or `"onednn"`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Faer => "faer",
            Backend::OneDnn => "onednn",
        }
    }
}

impl Precision {
    /// `"f32"` or `"bf16"`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// The backend [`select_backend`] set, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct BackendChoice {
    /// The backend in use.
    pub backend: Backend,
    /// Its precision (always f32 on faer).
    pub precision: Precision,
    /// One line for the log: library version, CPU units, overrides, or why
    /// oneDNN was not used.
    pub detail: String,
}

/// 0: faer, 1: oneDNN f32, 2: oneDNN bf16.
static ACTIVE: AtomicU8 = AtomicU8::new(0);

/// Sets the process's backend. `NN_BACKEND` and `NN_PRECISION`, when set,
/// replace `request` and `precision`. bf16 falls back to f32 (said in
/// `detail`) on a CPU with neither AMX-BF16 nor AVX-512-BF16. Fails when
/// oneDNN is asked for and cannot be loaded, or an override is not a valid
/// value; the message says which.
pub fn select_backend(
    request: BackendRequest,
    precision: Precision,
) -> Result<BackendChoice, String> {
    let mut notes = Vec::new();
    let request = match std::env::var("NN_BACKEND") {
        Ok(v) if !v.is_empty() => {
            let r: BackendRequest = v.parse().map_err(|e| format!("NN_BACKEND: {e}"))?;
            if r != request {
                notes.push(format!("NN_BACKEND={v} overrides the config"));
            }
            r
        }
        _ => request,
    };
    let mut precision = match std::env::var("NN_PRECISION") {
        Ok(v) if !v.is_empty() => {
            let p: Precision = v.parse().map_err(|e| format!("NN_PRECISION: {e}"))?;
            if p != precision {
                notes.push(format!("NN_PRECISION={v} overrides the config"));
            }
            p
        }
        _ => precision,
    };
    let choice = match request {
        BackendRequest::Faer => None,
        BackendRequest::OneDnn => Some(ctx().map_err(|e| format!("backend onednn: {e}"))?),
        BackendRequest::Auto => match ctx() {
            Ok(c) => Some(c),
            Err(e) => {
                notes.push(format!("oneDNN unavailable ({e})"));
                None
            }
        },
    };
    let Some(ctx) = choice else {
        ACTIVE.store(0, Ordering::SeqCst);
        notes.insert(0, "faer f32".into());
        return Ok(BackendChoice {
            backend: Backend::Faer,
            precision: Precision::F32,
            detail: notes.join("; "),
        });
    };
    let units = cpu_bf16_units();
    if precision == Precision::Bf16 && units.is_empty() {
        notes.push("the CPU has neither AMX-BF16 nor AVX-512-BF16: f32".into());
        precision = Precision::F32;
    }
    ACTIVE.store(
        match precision {
            Precision::F32 => 1,
            Precision::Bf16 => 2,
        },
        Ordering::SeqCst,
    );
    notes.insert(
        0,
        format!(
            "oneDNN {} {} (CPU bf16 units: {})",
            ctx.version,
            precision.name(),
            if units.is_empty() {
                "none".to_string()
            } else {
                units.join(", ")
            }
        ),
    );
    Ok(BackendChoice {
        backend: Backend::OneDnn,
        precision,
        detail: notes.join("; "),
    })
}

thread_local! {
    /// A backend set for this thread alone by [`with_backend`].
    static LOCAL: std::cell::Cell<Option<u8>> = const { std::cell::Cell::new(None) };
}

/// Whether the CPU has bf16 matrix units (AMX-BF16 or AVX-512-BF16), on
/// which alone oneDNN 2.6 has bf16 convolutions and matmuls.
pub fn bf16_supported() -> bool {
    !cpu_bf16_units().is_empty()
}

/// Runs `f` with `backend` and `precision` on this thread only (tests
/// compare backends side by side this way; no environment override
/// applies). Fails when oneDNN is asked for and cannot be loaded. bf16 on
/// a CPU without bf16 units runs in f32, as [`select_backend`] chooses.
pub fn with_backend<R>(
    backend: Backend,
    precision: Precision,
    f: impl FnOnce() -> R,
) -> Result<R, String> {
    let code = match (backend, precision) {
        (Backend::Faer, _) => 0,
        (Backend::OneDnn, p) => {
            ctx()?;
            match p {
                Precision::F32 => 1,
                Precision::Bf16 if !bf16_supported() => 1,
                Precision::Bf16 => 2,
            }
        }
    };
    struct Restore(Option<u8>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOCAL.with(|l| l.set(self.0));
        }
    }
    let _restore = Restore(LOCAL.with(|l| l.replace(Some(code))));
    Ok(f())
}

thread_local! {
    /// Set by [`without_staging`] on this thread.
    static NO_STAGING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every layer boundary an f32 tensor: no layer writes its
/// output straight into the bf16 input of a oneDNN convolution after it
/// ([`crate::Module::staged_input`]). The results are the same bit for
/// bit; tests and `learner bench` compare the two this way.
pub fn without_staging<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            NO_STAGING.with(|s| s.set(self.0));
        }
    }
    let _restore = Restore(NO_STAGING.with(|s| s.replace(true)));
    f()
}

/// Whether a layer may lend its bf16 input to the layer before it: oneDNN
/// in bf16, outside [`without_staging`], and unless the environment sets
/// `NN_STAGING=0` (read once).
pub(crate) fn staging() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    active() == Some(Precision::Bf16)
        && !NO_STAGING.with(|s| s.get())
        && !*OFF.get_or_init(|| std::env::var("NN_STAGING").is_ok_and(|v| v.trim() == "0"))
}

static STAGED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Convolutions run so far on an input the layer before wrote in bf16
/// (see [`crate::Module::staged_input`]), in this process.
pub fn staged_runs() -> u64 {
    STAGED.load(Ordering::Relaxed)
}

fn count_staged() {
    STAGED.fetch_add(1, Ordering::Relaxed);
}

/// The backend in use now on this thread.
pub fn current_backend() -> (Backend, Precision) {
    let code = LOCAL
        .with(|l| l.get())
        .unwrap_or_else(|| ACTIVE.load(Ordering::Relaxed));
    match code {
        0 => (Backend::Faer, Precision::F32),
        1 => (Backend::OneDnn, Precision::F32),
        _ => (Backend::OneDnn, Precision::Bf16),
    }
}

/// The precision of the oneDNN primitives when oneDNN is in use.
pub(crate) fn active() -> Option<Precision> {
    match current_backend() {
        (Backend::Faer, _) => None,
        (Backend::OneDnn, p) => Some(p),
    }
}

/// Whether `libdnnl.so.2` (2.6) can be loaded here, and if not why.
pub fn available() -> Result<String, String> {
    ctx().map(|c| c.version.clone())
}

/// The oneDNN implementations (`impl_info_str`) the primitives created so
/// far got, each once, with the operation they serve, e.g.
/// `conv fwd bf16: brgconv:avx512_core_amx_bf16`.
pub fn kernels() -> Vec<String> {
    KERNELS
        .lock()
        .map(|k| k.iter().cloned().collect())
        .unwrap_or_default()
}

static KERNELS: Mutex<BTreeSet<String>> = Mutex::new(BTreeSet::new());

/// The CPU's bf16 matrix and vector units, by name.
fn cpu_bf16_units() -> Vec<&'static str> {
    let mut units = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid_count;
        // SAFETY: cpuid exists on every x86_64 CPU; leaf 7 is checked
        // against the highest leaf first.
        #[allow(unused_unsafe)]
        let (max, l70, l71) = unsafe {
            (
                __cpuid_count(0, 0).eax,
                __cpuid_count(7, 0),
                __cpuid_count(7, 1),
            )
        };
        if max >= 7 {
            if l70.edx & (1 << 22) != 0 {
                units.push("AMX-BF16");
            }
            if l71.eax & (1 << 5) != 0 {
                units.push("AVX-512-BF16");
            }
        }
    }
    units
}

struct Ctx {
    api: Api,
    engine: ffi::Engine,
    version: String,
}

// SAFETY: a oneDNN CPU engine may be used from any thread; streams, which
// are not shared, are per thread (`STREAM`).
unsafe impl Send for Ctx {}
// SAFETY: as above; the function table is immutable.
unsafe impl Sync for Ctx {}

static CTX: OnceLock<Result<Ctx, String>> = OnceLock::new();

fn ctx() -> Result<&'static Ctx, String> {
    CTX.get_or_init(load).as_ref().map_err(Clone::clone)
}

fn load() -> Result<Ctx, String> {
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        // SAFETY: set once, before the OpenMP runtime is loaded (it reads
        // the variable at load); the binaries select their backend at start,
        // before they spawn threads that read the environment.
        unsafe { std::env::set_var("OMP_WAIT_POLICY", "passive") };
    }
    // SAFETY: loading runs the library's initialisers, which are oneDNN's
    // and OpenMP's own.
    let lib = unsafe { libloading::Library::new("libdnnl.so.2") }.map_err(|e| {
        format!("cannot load libdnnl.so.2 ({e}); install libdnnl-dev (launch/setup.sh)")
    })?;
    // SAFETY: the library is libdnnl; its 2.6 signatures are declared in
    // ffi.rs, and the version is checked before anything else is called.
    let api = unsafe { Api::load(lib) }?;
    // SAFETY: dnnl_version returns a pointer to a static struct.
    let v = unsafe { &*(api.dnnl_version)() };
    let version = format!("{}.{}.{}", v.major, v.minor, v.patch);
    if (v.major, v.minor) != (2, 6) {
        return Err(format!(
            "libdnnl.so.2 is version {version}; this build speaks the 2.6 API"
        ));
    }
    let mut engine = std::ptr::null_mut();
    // SAFETY: a valid out-pointer; CPU engine 0.
    check(
        unsafe { (api.dnnl_engine_create)(&mut engine, ffi::ENGINE_CPU, 0) },
        "dnnl_engine_create",
    )?;
    Ok(Ctx {
        api,
        engine,
        version,
    })
}

fn check(status: ffi::Status, what: &str) -> Result<(), String> {
    if status == ffi::SUCCESS {
        Ok(())
    } else {
        Err(format!("{what} failed: dnnl status {status}"))
    }
}

/// Inference shapes (batch sizes) whose primitives a layer keeps.
const INFER_SHAPES: usize = 6;

/// The plan in `cache` that `fits`, or a new one from `make` (the oldest is
/// dropped past [`INFER_SHAPES`]): a layer's inference primitives by shape.
pub(crate) fn cached_plan<T>(
    cache: &mut Vec<T>,
    fits: impl Fn(&T) -> bool,
    make: impl FnOnce() -> T,
) -> &mut T {
    let at = match cache.iter().position(fits) {
        Some(i) => i,
        None => {
            if cache.len() >= INFER_SHAPES {
                cache.remove(0);
            }
            cache.push(make());
            cache.len() - 1
        }
    };
    &mut cache[at]
}

/// The loaded context; only called where [`active`] said oneDNN is in use
/// (which required it to load).
fn api() -> &'static Ctx {
    ctx().expect("oneDNN is in use, so it loaded")
}

/// Panics with oneDNN's status: a failure after a primitive was created is
/// a bug (shapes were checked), not an input error.
fn ok(status: ffi::Status, what: &str) {
    if let Err(e) = check(status, what) {
        panic!("oneDNN: {e}");
    }
}

thread_local! {
    static STREAM: ffi::Stream = {
        let c = api();
        let mut s = std::ptr::null_mut();
        // SAFETY: a valid out-pointer and engine.
        ok(unsafe { (c.api.dnnl_stream_create)(&mut s, c.engine, ffi::STREAM_DEFAULT) }, "dnnl_stream_create");
        s
    };
}

/// Sets OpenMP's thread count to the crate's.
fn set_omp_threads() {
    set_omp_threads_to(crate::threads());
}

fn set_omp_threads_to(n: usize) {
    if let Some(f) = api().api.omp_set_num_threads {
        // SAFETY: plain OpenMP call.
        unsafe { f(n as c_int) };
    }
}

/// Bytes of the largest tensor below which a primitive runs on one thread:
/// waking OpenMP's sleeping threads (`OMP_WAIT_POLICY=passive`) costs
/// about 100 us a call here, more than a product or conversion of this
/// size gains from a second thread (measured with `DNNL_VERBOSE=1` on
/// `configs/walker-pixels.toml`: a 256x256 weight conversion took 124 us).
const ONE_THREAD_BYTES: usize = 1 << 20;

/// The size in bytes of a memory descriptor.
fn md_bytes(m: &MemoryDesc) -> usize {
    // SAFETY: an initialised descriptor.
    unsafe { (api().api.dnnl_memory_desc_get_size)(m) }
}

/// The largest tensor a primitive descriptor reads or writes, in bytes.
fn pd_bytes(pd: ffi::PrimitiveDesc) -> usize {
    [
        ffi::QUERY_SRC_MD,
        ffi::QUERY_DIFF_SRC_MD,
        ffi::QUERY_WEIGHTS_MD,
        ffi::QUERY_DIFF_WEIGHTS_MD,
        ffi::QUERY_DST_MD,
        ffi::QUERY_DIFF_DST_MD,
    ]
    .into_iter()
    .map(|q| {
        // SAFETY: a live descriptor; a query it does not answer is null.
        let p = unsafe { (api().api.dnnl_primitive_desc_query_md)(pd, q, 0) };
        if p.is_null() {
            0
        } else {
            // SAFETY: non-null, points to a descriptor the pd owns.
            md_bytes(unsafe { &*p })
        }
    })
    .max()
    .unwrap_or(0)
}

/// A memory descriptor of `dims` in f32 or bf16 with a format tag.
fn md(dims: &[usize], dt: c_int, tag: c_int) -> MemoryDesc {
    let d: Vec<i64> = dims.iter().map(|&x| x as i64).collect();
    let mut m = MemoryDesc::zeroed();
    // SAFETY: `m` is a 2.6 memory descriptor; `d` holds `dims.len()` dims.
    ok(
        unsafe {
            (api().api.dnnl_memory_desc_init_by_tag)(&mut m, d.len() as c_int, d.as_ptr(), dt, tag)
        },
        "dnnl_memory_desc_init_by_tag",
    );
    m
}

fn md_equal(a: &MemoryDesc, b: &MemoryDesc) -> bool {
    // SAFETY: two initialised descriptors.
    unsafe { (api().api.dnnl_memory_desc_equal)(a, b) != 0 }
}

fn dt_of(p: Precision) -> c_int {
    match p {
        Precision::F32 => ffi::DT_F32,
        Precision::Bf16 => ffi::DT_BF16,
    }
}

/// A memory object; owned buffer or a handle set per call.
struct Mem(ffi::Memory);

// SAFETY: a memory object is plain data owned by its layer.
unsafe impl Send for Mem {}
// SAFETY: a layer (shared with other threads by its faer `infer` program)
// touches its oneDNN memory only from its own `forward`, `backward` and
// `infer`, which take it mutably.
unsafe impl Sync for Mem {}

impl Mem {
    fn new(md: &MemoryDesc, handle: *mut c_void) -> Mem {
        let c = api();
        let mut m = std::ptr::null_mut();
        // SAFETY: valid descriptor and engine; the handle is ALLOCATE or NONE.
        ok(
            unsafe { (c.api.dnnl_memory_create)(&mut m, md, c.engine, handle) },
            "dnnl_memory_create",
        );
        Mem(m)
    }

    /// A buffer the library owns.
    fn alloc(md: &MemoryDesc) -> Mem {
        Mem::new(md, ffi::MEMORY_ALLOCATE)
    }

    /// A memory over a buffer of ours, set by [`Mem::point`] before each use.
    fn user(md: &MemoryDesc) -> Mem {
        Mem::new(md, ffi::MEMORY_NONE)
    }

    fn point(&self, ptr: *const f32) {
        // SAFETY: the caller's buffer holds the descriptor's size and
        // outlives the execution that follows (it is executed before return).
        ok(
            unsafe { (api().api.dnnl_memory_set_data_handle)(self.0, ptr as *mut c_void) },
            "dnnl_memory_set_data_handle",
        );
    }

    fn handle(&self) -> *mut c_void {
        let mut h = std::ptr::null_mut();
        // SAFETY: valid memory and out-pointer.
        ok(
            unsafe { (api().api.dnnl_memory_get_data_handle)(self.0, &mut h) },
            "dnnl_memory_get_data_handle",
        );
        h
    }
}

impl Drop for Mem {
    fn drop(&mut self) {
        // SAFETY: created by dnnl_memory_create, destroyed once.
        unsafe { (api().api.dnnl_memory_destroy)(self.0) };
    }
}

/// A primitive and its descriptor.
struct Prim {
    pd: ffi::PrimitiveDesc,
    raw: ffi::Primitive,
    /// OpenMP threads it was made for and runs on: the crate's, or one for
    /// a small problem ([`ONE_THREAD_BYTES`]).
    threads: usize,
}

// SAFETY: primitives may execute from any thread (one at a time here: each
// is owned by one layer).
unsafe impl Send for Prim {}
// SAFETY: as for `Mem`: executed only from the owning layer's `&mut self` methods.
unsafe impl Sync for Prim {}

impl Prim {
    /// The primitive of an operation descriptor, or None when oneDNN has no
    /// implementation for it.
    fn from_desc(desc: *const c_void, hint: Option<&Prim>, label: &str) -> Option<Prim> {
        let c = api();
        let create = |threads: usize| {
            // oneDNN sizes its work split by the thread count at creation.
            set_omp_threads_to(threads);
            let mut pd = std::ptr::null_mut();
            // SAFETY: an initialised operation descriptor; a null attribute
            // is the default; the hint is a live forward descriptor.
            let status = unsafe {
                (c.api.dnnl_primitive_desc_create)(
                    &mut pd,
                    desc,
                    std::ptr::null_mut(),
                    c.engine,
                    hint.map_or(std::ptr::null_mut(), |h| h.pd),
                )
            };
            (status == ffi::SUCCESS).then_some(pd)
        };
        let mut threads = crate::threads();
        let mut pd = create(threads)?;
        if threads > 1 && pd_bytes(pd) < ONE_THREAD_BYTES {
            // SAFETY: created above, not used since.
            unsafe { (c.api.dnnl_primitive_desc_destroy)(pd) };
            threads = 1;
            pd = create(threads)?;
        }
        set_omp_threads();
        let prim = Prim::from_pd(pd, threads);
        if !label.is_empty()
            && let Ok(mut k) = KERNELS.lock()
        {
            k.insert(format!("{label}: {}", prim.impl_name()));
        }
        Some(prim)
    }

    /// Whether oneDNN fell back to its reference (scalar) implementation.
    fn is_reference(&self) -> bool {
        self.impl_name().starts_with("ref")
    }

    /// Records the implementation under `label` for [`kernels`].
    fn record(&self, label: &str) {
        if let Ok(mut k) = KERNELS.lock() {
            k.insert(format!("{label}: {}", self.impl_name()));
        }
    }

    /// The primitive of a descriptor made at `threads` OpenMP threads.
    fn from_pd(pd: ffi::PrimitiveDesc, threads: usize) -> Prim {
        let mut raw = std::ptr::null_mut();
        set_omp_threads_to(threads);
        // SAFETY: a live primitive descriptor.
        ok(
            unsafe { (api().api.dnnl_primitive_create)(&mut raw, pd) },
            "dnnl_primitive_create",
        );
        set_omp_threads();
        Prim { pd, raw, threads }
    }

    fn reorder(from: &MemoryDesc, to: &MemoryDesc) -> Prim {
        let c = api();
        let threads = if md_bytes(from).max(md_bytes(to)) < ONE_THREAD_BYTES {
            1
        } else {
            crate::threads()
        };
        set_omp_threads_to(threads);
        let mut pd = std::ptr::null_mut();
        // SAFETY: two initialised descriptors on the CPU engine.
        ok(
            unsafe {
                (c.api.dnnl_reorder_primitive_desc_create)(
                    &mut pd,
                    from,
                    c.engine,
                    to,
                    c.engine,
                    std::ptr::null_mut(),
                )
            },
            "dnnl_reorder_primitive_desc_create",
        );
        Prim::from_pd(pd, threads)
    }

    fn md(&self, what: c_int) -> MemoryDesc {
        // SAFETY: a live descriptor; the returned pointer stays valid while
        // it lives, and is copied at once.
        let p = unsafe { (api().api.dnnl_primitive_desc_query_md)(self.pd, what, 0) };
        assert!(!p.is_null(), "oneDNN: descriptor has no memory {what}");
        // SAFETY: non-null and points to a descriptor.
        unsafe { *p }
    }

    fn impl_name(&self) -> String {
        let mut s: *const std::ffi::c_char = std::ptr::null();
        // SAFETY: the query writes a pointer to a string the descriptor owns.
        let status = unsafe {
            (api().api.dnnl_primitive_desc_query)(
                self.pd,
                ffi::QUERY_IMPL_INFO_STR,
                0,
                &mut s as *mut _ as *mut c_void,
            )
        };
        if status != ffi::SUCCESS || s.is_null() {
            return "?".into();
        }
        // SAFETY: a NUL-terminated string owned by the descriptor.
        unsafe { CStr::from_ptr(s) }.to_string_lossy().into_owned()
    }

    fn run(&self, args: &[ExecArg]) {
        set_omp_threads_to(self.threads);
        STREAM.with(|&s| {
            // SAFETY: the arguments are live memory objects over buffers of
            // the sizes this primitive was made for; execution is complete
            // when `dnnl_stream_wait` returns.
            ok(
                unsafe {
                    (api().api.dnnl_primitive_execute)(
                        self.raw,
                        s,
                        args.len() as c_int,
                        args.as_ptr(),
                    )
                },
                "dnnl_primitive_execute",
            );
            // SAFETY: a live stream.
            ok(
                unsafe { (api().api.dnnl_stream_wait)(s) },
                "dnnl_stream_wait",
            );
        });
    }
}

impl Drop for Prim {
    fn drop(&mut self) {
        let a = &api().api;
        // SAFETY: created once, destroyed once, primitive first.
        unsafe {
            (a.dnnl_primitive_destroy)(self.raw);
            (a.dnnl_primitive_desc_destroy)(self.pd);
        }
    }
}

fn arg(arg: c_int, m: ffi::Memory) -> ExecArg {
    ExecArg { arg, memory: m }
}

/// How 8-bit pixels become a primitive's input ([`Stage::load_pixels`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PixelWrite {
    /// Straight into the primitive's plain NHWC bf16 buffer.
    Bf16,
    /// Straight into its plain NHWC f32 buffer.
    F32,
    /// Through an f32 NHWC copy and the stage's usual conversion.
    Convert,
}

/// A tensor crossing between this crate's layout (f32, plain) and a
/// primitive's: a memory over our buffer and, when the two descriptors
/// differ (or a copy must be kept), a library-owned buffer in the
/// primitive's layout with the reorder between them.
struct Stage {
    outer: Mem,
    inner: Option<(Mem, Prim)>,
}

impl Stage {
    /// Our `user` layout into the primitive's `prim` (`keep`: always copy,
    /// so the primitive's copy outlives our buffer).
    fn input(user: &MemoryDesc, prim: &MemoryDesc, keep: bool) -> Stage {
        let inner =
            (keep || !md_equal(user, prim)).then(|| (Mem::alloc(prim), Prim::reorder(user, prim)));
        Stage {
            outer: Mem::user(user),
            inner,
        }
    }

    /// The primitive's `prim` layout out into our `user`.
    fn output(prim: &MemoryDesc, user: &MemoryDesc) -> Stage {
        let inner = (!md_equal(user, prim)).then(|| (Mem::alloc(prim), Prim::reorder(prim, user)));
        Stage {
            outer: Mem::user(user),
            inner,
        }
    }

    /// Input: converts `data` and returns the memory the primitive reads.
    fn load(&self, data: *const f32) -> ffi::Memory {
        self.outer.point(data);
        match &self.inner {
            Some((m, r)) => {
                r.run(&[arg(ffi::ARG_FROM, self.outer.0), arg(ffi::ARG_TO, m.0)]);
                m.0
            }
            None => self.outer.0,
        }
    }

    /// Input from 8-bit pixels read as `x / 255`, in this stage's user
    /// layout (NHWC): written straight into the primitive's buffer where
    /// `write` says it is plain NHWC bf16 or f32, else converted to f32 in
    /// `scratch` first and loaded as usual.
    fn load_pixels(&self, pixels: &[u8], write: PixelWrite, scratch: &mut Vec<f32>) -> ffi::Memory {
        match (write, &self.inner) {
            (PixelWrite::Bf16, Some((m, _))) => {
                // SAFETY: `write` is Bf16 only for a buffer of exactly one
                // bf16 per pixel byte (checked when the stage's plan was made).
                let dst =
                    unsafe { std::slice::from_raw_parts_mut(m.handle() as *mut u16, pixels.len()) };
                crate::kernels::bytes_to_unit_bf16(pixels, dst);
                m.0
            }
            (PixelWrite::F32, Some((m, _))) => {
                // SAFETY: as above, one f32 per pixel byte.
                let dst =
                    unsafe { std::slice::from_raw_parts_mut(m.handle() as *mut f32, pixels.len()) };
                crate::kernels::bytes_to_unit(pixels, dst);
                m.0
            }
            _ => {
                // Grows or shrinks only (no zeroing of a buffer of this size).
                scratch.resize(pixels.len(), 0.0);
                crate::kernels::bytes_to_unit(pixels, scratch);
                self.load(scratch.as_ptr())
            }
        }
    }

    /// How pixels `[n, c, h, w]` (NHWC bytes) reach the primitive of
    /// `prim` through this stage: straight into its own buffer when it has
    /// one in plain NHWC bf16 or f32, else through f32.
    fn pixel_write(&self, dims: [usize; 4], prim: &MemoryDesc) -> PixelWrite {
        if self.inner.is_none() {
            return PixelWrite::Convert;
        }
        if md_equal(prim, &md(&dims, ffi::DT_BF16, ffi::TAG_ACDB)) {
            PixelWrite::Bf16
        } else if md_equal(prim, &md(&dims, ffi::DT_F32, ffi::TAG_ACDB)) {
            PixelWrite::F32
        } else {
            PixelWrite::Convert
        }
    }

    /// Input from another memory object's buffer (in this stage's user layout).
    fn load_from(&self, other: &Mem) -> ffi::Memory {
        self.load(other.handle() as *const f32)
    }

    /// The memory the primitive reads after the last `load` (the kept copy).
    fn kept(&self) -> &Mem {
        self.inner.as_ref().map_or(&self.outer, |(m, _)| m)
    }

    /// Output: the memory the primitive writes for `data`; [`Stage::store`]
    /// then converts it into `data`.
    fn target(&self, data: *mut f32) -> ffi::Memory {
        self.outer.point(data);
        self.inner.as_ref().map_or(self.outer.0, |(m, _)| m.0)
    }

    fn store(&self) {
        if let Some((m, r)) = &self.inner {
            r.run(&[arg(ffi::ARG_FROM, m.0), arg(ffi::ARG_TO, self.outer.0)]);
        }
    }
}

/// The machine's roof at the crate's thread count, in GFLOP/s: the larger
/// of a 2048^3 matrix product and a large 3x3 convolution (64 to 64
/// channels on 32x32 frames, batch 64) on oneDNN at `precision`, each the
/// best of a few runs (primitive time only; inputs converted once).
pub fn roof_gflops(precision: Precision) -> Result<f64, String> {
    ctx()?;
    if precision == Precision::Bf16 && !bf16_supported() {
        // oneDNN 2.6 has no bf16 matmul or convolution on such a CPU.
        return Err("the CPU has neither AMX-BF16 nor AVX-512-BF16".into());
    }
    let best = |f: &dyn Fn(), flop: f64| {
        f();
        (0..5)
            .map(|_| {
                let t = std::time::Instant::now();
                f();
                flop / t.elapsed().as_secs_f64() / 1e9
            })
            .fold(0.0f64, f64::max)
    };
    let dt = dt_of(precision);
    let n = 2048;
    let a = md(&[n, n], dt, ffi::TAG_AB);
    let b = md(&[n, n], dt, ffi::TAG_ANY);
    let c = md(&[n, n], ffi::DT_F32, ffi::TAG_AB);
    let mm = matmul::matmul(&a, &b, None, &c, "");
    let (ma, mb, mc) = (
        Mem::alloc(&a),
        Mem::alloc(&mm.md(ffi::QUERY_WEIGHTS_MD)),
        Mem::alloc(&c),
    );
    let matmul_gflops = best(
        &|| {
            mm.run(&[
                arg(ffi::ARG_SRC, ma.0),
                arg(ffi::ARG_WEIGHTS, mb.0),
                arg(ffi::ARG_DST, mc.0),
            ])
        },
        2.0 * (n * n * n) as f64,
    );
    let shape = conv::ConvShape {
        n: 64,
        c: 64,
        h: 32,
        w: 32,
        o: 64,
        stride: 1,
        src_nhwc: true,
    };
    let conv = conv::ConvInfer::new(shape, precision);
    let run = conv.prepared();
    let conv_gflops = best(&run, 2.0 * (64usize * 64 * 64 * 9 * 32 * 32) as f64);
    Ok(matmul_gflops.max(conv_gflops))
}
