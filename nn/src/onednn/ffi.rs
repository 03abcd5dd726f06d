//! The part of oneDNN 2.6's C API (`dnnl.h`, Debian `libdnnl-dev` 2.6.3)
//! this crate calls, resolved at run time from `libdnnl.so.2`.
//!
//! The 2.x API fills operation and memory descriptors, plain C structs,
//! through `*_init` functions and reads them back through queries only, so
//! they are opaque byte arrays here of their exact 2.6 sizes (`sizeof` in
//! the installed headers; the library's version is checked at load, and a
//! library of another major.minor is refused).
//!
//! Constants are the values of `dnnl_types.h` 2.6.3.

use std::ffi::{c_char, c_int, c_uint, c_void};

/// `dnnl_status_t`.
pub type Status = c_int;
/// `dnnl_engine_t`.
pub type Engine = *mut c_void;
/// `dnnl_stream_t`.
pub type Stream = *mut c_void;
/// `dnnl_memory_t`.
pub type Memory = *mut c_void;
/// `dnnl_primitive_desc_t`.
pub type PrimitiveDesc = *mut c_void;
/// `dnnl_primitive_t`.
pub type Primitive = *mut c_void;
/// `dnnl_primitive_attr_t`.
pub type Attr = *mut c_void;

/// `dnnl_memory_desc_t` (696 bytes in 2.6).
#[repr(C, align(8))]
#[derive(Clone, Copy)]
pub struct MemoryDesc(pub [u8; 696]);

impl MemoryDesc {
    pub const fn zeroed() -> Self {
        MemoryDesc([0; 696])
    }
}

/// `dnnl_convolution_desc_t` (5976 bytes in 2.6).
#[repr(C, align(8))]
pub struct ConvDesc(pub [u8; 5976]);

/// `dnnl_matmul_desc_t` (2800 bytes in 2.6).
#[repr(C, align(8))]
pub struct MatmulDesc(pub [u8; 2800]);

/// `dnnl_exec_arg_t`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct ExecArg {
    pub arg: c_int,
    pub memory: Memory,
}

/// `dnnl_version_t`.
#[repr(C)]
pub struct Version {
    pub major: c_int,
    pub minor: c_int,
    pub patch: c_int,
    pub hash: *const c_char,
    pub cpu_runtime: c_uint,
    pub gpu_runtime: c_uint,
}

pub const SUCCESS: Status = 0;
pub const ENGINE_CPU: c_int = 1;
pub const STREAM_DEFAULT: c_uint = 1;
pub const DT_BF16: c_int = 2;
pub const DT_F32: c_int = 3;
pub const TAG_ANY: c_int = 1;
pub const TAG_A: c_int = 2;
pub const TAG_AB: c_int = 3;
pub const TAG_ABCD: c_int = 5;
pub const TAG_BA: c_int = 22;
pub const TAG_ACDB: c_int = 20;
pub const FORWARD_TRAINING: c_int = 64;
pub const FORWARD_INFERENCE: c_int = 96;
pub const CONVOLUTION_DIRECT: c_int = 1;
pub const QUERY_IMPL_INFO_STR: c_int = 8;
pub const QUERY_SRC_MD: c_int = 129;
pub const QUERY_DIFF_SRC_MD: c_int = 130;
pub const QUERY_WEIGHTS_MD: c_int = 131;
pub const QUERY_DIFF_WEIGHTS_MD: c_int = 132;
pub const QUERY_DST_MD: c_int = 133;
pub const QUERY_DIFF_DST_MD: c_int = 134;
pub const ARG_SRC: c_int = 1;
pub const ARG_DST: c_int = 17;
pub const ARG_WEIGHTS: c_int = 33;
pub const ARG_BIAS: c_int = 41;
pub const ARG_DIFF_SRC: c_int = 129;
pub const ARG_DIFF_DST: c_int = 145;
pub const ARG_DIFF_WEIGHTS: c_int = 161;
pub const ARG_DIFF_BIAS: c_int = 169;
pub const ARG_FROM: c_int = 1;
pub const ARG_TO: c_int = 17;
/// `DNNL_MEMORY_ALLOCATE`: the library allocates the buffer.
pub const MEMORY_ALLOCATE: *mut c_void = usize::MAX as *mut c_void;
/// `DNNL_MEMORY_NONE`: no buffer until a handle is set.
pub const MEMORY_NONE: *mut c_void = std::ptr::null_mut();

macro_rules! api {
    ($($name:ident : fn($($arg:ty),*) $(-> $ret:ty)?;)*) => {
        /// The resolved entry points (field names are the C names).
        #[allow(non_snake_case)]
        pub struct Api {
            $(pub $name: unsafe extern "C" fn($($arg),*) $(-> $ret)?,)*
            /// `omp_set_num_threads` of the OpenMP runtime oneDNN links
            /// (absent for a build on another threading runtime).
            pub omp_set_num_threads: Option<unsafe extern "C" fn(c_int)>,
            _lib: libloading::Library,
        }

        impl Api {
            /// Resolves every entry point of `lib`.
            ///
            /// # Safety
            /// `lib` must be oneDNN 2.6's `libdnnl`, whose functions have the
            /// signatures declared here.
            pub unsafe fn load(lib: libloading::Library) -> Result<Self, String> {
                $(
                    // SAFETY: the caller guarantees the library and so the
                    // signature; the pointer outlives `lib` only inside `Api`,
                    // which owns `lib`.
                    let $name = unsafe {
                        *lib.get::<unsafe extern "C" fn($($arg),*) $(-> $ret)?>(
                            concat!(stringify!($name), "\0").as_bytes(),
                        )
                        .map_err(|e| format!("symbol {}: {e}", stringify!($name)))?
                    };
                )*
                // SAFETY: `omp_set_num_threads(int)` is OpenMP's signature;
                // dlsym on the library's handle also searches its
                // dependencies (libgomp).
                let omp_set_num_threads = unsafe {
                    lib.get::<unsafe extern "C" fn(c_int)>(b"omp_set_num_threads\0")
                        .ok()
                        .map(|s| *s)
                };
                Ok(Api { $($name,)* omp_set_num_threads, _lib: lib })
            }
        }
    };
}

api! {
    dnnl_version: fn() -> *const Version;
    dnnl_engine_create: fn(*mut Engine, c_int, usize) -> Status;
    dnnl_stream_create: fn(*mut Stream, Engine, c_uint) -> Status;
    dnnl_stream_wait: fn(Stream) -> Status;
    dnnl_memory_desc_init_by_tag: fn(*mut MemoryDesc, c_int, *const i64, c_int, c_int) -> Status;
    dnnl_memory_desc_equal: fn(*const MemoryDesc, *const MemoryDesc) -> c_int;
    dnnl_memory_desc_get_size: fn(*const MemoryDesc) -> usize;
    dnnl_memory_create: fn(*mut Memory, *const MemoryDesc, Engine, *mut c_void) -> Status;
    dnnl_memory_set_data_handle: fn(Memory, *mut c_void) -> Status;
    dnnl_memory_get_data_handle: fn(Memory, *mut *mut c_void) -> Status;
    dnnl_memory_destroy: fn(Memory) -> Status;
    dnnl_convolution_forward_desc_init: fn(
        *mut ConvDesc, c_int, c_int,
        *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc,
        *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_convolution_backward_data_desc_init: fn(
        *mut ConvDesc, c_int,
        *const MemoryDesc, *const MemoryDesc, *const MemoryDesc,
        *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_convolution_backward_weights_desc_init: fn(
        *mut ConvDesc, c_int,
        *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc,
        *const i64, *const i64, *const i64
    ) -> Status;
    dnnl_matmul_desc_init: fn(
        *mut MatmulDesc,
        *const MemoryDesc, *const MemoryDesc, *const MemoryDesc, *const MemoryDesc
    ) -> Status;
    dnnl_reorder_primitive_desc_create: fn(
        *mut PrimitiveDesc, *const MemoryDesc, Engine, *const MemoryDesc, Engine, Attr
    ) -> Status;
    dnnl_primitive_desc_create: fn(*mut PrimitiveDesc, *const c_void, Attr, Engine, PrimitiveDesc) -> Status;
    dnnl_primitive_desc_query: fn(PrimitiveDesc, c_int, c_int, *mut c_void) -> Status;
    dnnl_primitive_desc_query_md: fn(PrimitiveDesc, c_int, c_int) -> *const MemoryDesc;
    dnnl_primitive_desc_destroy: fn(PrimitiveDesc) -> Status;
    dnnl_primitive_create: fn(*mut Primitive, PrimitiveDesc) -> Status;
    dnnl_primitive_execute: fn(Primitive, Stream, c_int, *const ExecArg) -> Status;
    dnnl_primitive_destroy: fn(Primitive) -> Status;
}
