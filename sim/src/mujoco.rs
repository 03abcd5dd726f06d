//! Safe wrapper over the MuJoCo 2.2.2 C API: [`Model`], [`Data`], loading
//! with MuJoCo's own error message, named access and Jacobians.
//!
//! `mjModel` is read-only once compiled and may be shared between threads
//! (MuJoCo's documented threading model: one `mjModel`, one `mjData` per
//! thread), so a [`Model`] is `Send + Sync` and [`Data`] holds it in an
//! [`Arc`]; a [`Data`] is `Send` but not `Sync`.

use std::ffi::{CStr, CString, c_char, c_int};
use std::mem::MaybeUninit;
use std::path::Path;
use std::ptr::NonNull;
use std::sync::{Arc, Once};

use crate::SimError;
use crate::ffi;

/// The MuJoCo version this crate is written against (`mj_version()`).
pub const EXPECTED_VERSION: i32 = 222;

/// Size of the buffer MuJoCo writes its load error into.
const ERROR_BUFFER_LEN: usize = 1000;

/// The kinds of named MuJoCo objects this crate looks up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjKind {
    /// `mjOBJ_BODY`.
    Body,
    /// `mjOBJ_JOINT`.
    Joint,
    /// `mjOBJ_GEOM`.
    Geom,
    /// `mjOBJ_SITE`.
    Site,
    /// `mjOBJ_CAMERA`.
    Camera,
    /// `mjOBJ_ACTUATOR`.
    Actuator,
}

impl ObjKind {
    fn raw(self) -> c_int {
        let t = match self {
            ObjKind::Body => ffi::mjtObj__mjOBJ_BODY,
            ObjKind::Joint => ffi::mjtObj__mjOBJ_JOINT,
            ObjKind::Geom => ffi::mjtObj__mjOBJ_GEOM,
            ObjKind::Site => ffi::mjtObj__mjOBJ_SITE,
            ObjKind::Camera => ffi::mjtObj__mjOBJ_CAMERA,
            ObjKind::Actuator => ffi::mjtObj__mjOBJ_ACTUATOR,
        };
        t as c_int
    }

    /// Lower-case name used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            ObjKind::Body => "body",
            ObjKind::Joint => "joint",
            ObjKind::Geom => "geom",
            ObjKind::Site => "site",
            ObjKind::Camera => "camera",
            ObjKind::Actuator => "actuator",
        }
    }
}

/// The installed MuJoCo's version number (`222` for 2.2.2).
pub fn version() -> i32 {
    // SAFETY: mj_version takes no arguments and only returns a constant.
    unsafe { ffi::mj_version() }
}

fn check_version() -> Result<(), SimError> {
    let found = version();
    if found != EXPECTED_VERSION {
        return Err(SimError::VersionMismatch {
            expected: EXPECTED_VERSION,
            found,
        });
    }
    Ok(())
}

unsafe extern "C" fn on_mujoco_error(msg: *const c_char) {
    // SAFETY: MuJoCo passes a NUL-terminated message that lives for the call.
    let text = unsafe { CStr::from_ptr(msg) }.to_string_lossy();
    tracing::error!(message = %text, "MuJoCo fatal error");
    eprintln!("MuJoCo fatal error: {text}");
    // MuJoCo's default handler waits for Enter and exits; returning would
    // continue in an inconsistent state. Fail fast instead.
    std::process::abort();
}

unsafe extern "C" fn on_mujoco_warning(msg: *const c_char) {
    // SAFETY: MuJoCo passes a NUL-terminated message that lives for the call.
    let text = unsafe { CStr::from_ptr(msg) }.to_string_lossy();
    tracing::warn!(message = %text, "MuJoCo warning");
}

/// Installs the error and warning handlers once per process.
fn install_handlers() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // SAFETY: the two globals are plain function pointers read by MuJoCo
        // when it reports; `Once` guarantees a single writer, and no MuJoCo
        // call from this crate has started before the first load.
        unsafe {
            ffi::mju_user_error = Some(on_mujoco_error);
            ffi::mju_user_warning = Some(on_mujoco_warning);
        }
    });
}

/// A compiled MuJoCo model (`mjModel`), freed on drop.
#[derive(Debug)]
pub struct Model {
    ptr: NonNull<ffi::mjModel>,
}

// SAFETY: mjModel is plain heap memory owned by this value with no thread
// affinity; MuJoCo documents sharing one model between threads read-only,
// and every `&self` method here only reads it.
unsafe impl Send for Model {}
// SAFETY: see above; mutation needs `&mut self`.
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_loadXML and is deleted exactly once.
        unsafe { ffi::mj_deleteModel(self.ptr.as_ptr()) }
    }
}

/// Converts MuJoCo's error buffer to a trimmed string.
fn error_text(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).trim().to_string()
}

impl Model {
    /// Loads an MJCF (or URDF) file from disk.
    pub fn from_file(path: &Path) -> Result<Model, SimError> {
        check_version()?;
        install_handlers();
        let shown = path.display().to_string();
        let c_path = CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| {
            SimError::InvalidPath {
                path: shown.clone(),
            }
        })?;
        let mut err = [0u8; ERROR_BUFFER_LEN];
        // SAFETY: c_path is NUL-terminated; a null VFS means "disk"; err is a
        // writable buffer of the length passed.
        let raw = unsafe {
            ffi::mj_loadXML(
                c_path.as_ptr(),
                std::ptr::null(),
                err.as_mut_ptr().cast::<c_char>(),
                ERROR_BUFFER_LEN as c_int,
            )
        };
        match NonNull::new(raw) {
            Some(ptr) => Ok(Model { ptr }),
            None => Err(SimError::Load {
                source_name: shown,
                message: error_text(&err),
            }),
        }
    }

    /// Compiles an MJCF document held in memory, through MuJoCo's virtual
    /// file system (nothing touches the disk). `file_name` names it in
    /// errors and must be a bare file name ending in `.xml`.
    pub fn from_xml_str(file_name: &str, xml: &str) -> Result<Model, SimError> {
        check_version()?;
        install_handlers();
        let c_name = CString::new(file_name).map_err(|_| SimError::InvalidPath {
            path: file_name.to_string(),
        })?;
        let bytes = xml.as_bytes();
        let too_big = || SimError::Load {
            source_name: file_name.to_string(),
            message: format!(
                "document of {} bytes does not fit MuJoCo's VFS",
                bytes.len()
            ),
        };
        let size = c_int::try_from(bytes.len()).map_err(|_| too_big())?;
        let mut vfs: Box<MaybeUninit<ffi::mjVFS>> = Box::new_uninit();
        // SAFETY: mj_defaultVFS initialises the whole struct (it only sets
        // nfile = 0 and clears the tables), after which it is a valid mjVFS.
        let mut vfs: Box<ffi::mjVFS> = unsafe {
            ffi::mj_defaultVFS(vfs.as_mut_ptr());
            vfs.assume_init()
        };
        // SAFETY: vfs is a valid, initialised VFS and c_name NUL-terminated.
        let status = unsafe { ffi::mj_makeEmptyFileVFS(&mut *vfs, c_name.as_ptr(), size) };
        if status != 0 {
            // SAFETY: vfs is valid; deleting frees whatever was allocated.
            unsafe { ffi::mj_deleteVFS(&mut *vfs) };
            return Err(too_big());
        }
        // SAFETY: vfs is valid and c_name NUL-terminated.
        let index = unsafe { ffi::mj_findFileVFS(&*vfs, c_name.as_ptr()) };
        let index = usize::try_from(index).map_err(|_| too_big())?;
        let dest = vfs.filedata[index].cast::<u8>();
        // SAFETY: mj_makeEmptyFileVFS allocated `size` bytes at filedata[index],
        // which do not overlap `bytes`.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), dest, bytes.len()) };
        let mut err = [0u8; ERROR_BUFFER_LEN];
        // SAFETY: arguments valid as above; MuJoCo reads the file from the VFS.
        let raw = unsafe {
            ffi::mj_loadXML(
                c_name.as_ptr(),
                &*vfs,
                err.as_mut_ptr().cast::<c_char>(),
                ERROR_BUFFER_LEN as c_int,
            )
        };
        // SAFETY: the compiled model no longer refers to VFS memory.
        unsafe { ffi::mj_deleteVFS(&mut *vfs) };
        match NonNull::new(raw) {
            Some(ptr) => Ok(Model { ptr }),
            None => Err(SimError::Load {
                source_name: file_name.to_string(),
                message: error_text(&err),
            }),
        }
    }

    pub(crate) fn raw(&self) -> &ffi::mjModel {
        // SAFETY: ptr is valid for the model's lifetime.
        unsafe { self.ptr.as_ref() }
    }

    pub(crate) fn as_ptr(&self) -> *const ffi::mjModel {
        self.ptr.as_ptr()
    }

    /// Number of generalised coordinates.
    pub fn nq(&self) -> usize {
        self.raw().nq as usize
    }
    /// Number of degrees of freedom.
    pub fn nv(&self) -> usize {
        self.raw().nv as usize
    }
    /// Number of actuators.
    pub fn nu(&self) -> usize {
        self.raw().nu as usize
    }
    /// Number of bodies (the world body 0 included).
    pub fn nbody(&self) -> usize {
        self.raw().nbody as usize
    }
    /// Number of geoms.
    pub fn ngeom(&self) -> usize {
        self.raw().ngeom as usize
    }
    /// Physics timestep in seconds.
    pub fn timestep(&self) -> f64 {
        self.raw().opt.timestep
    }

    /// Id of the named object, or an error naming kind and name.
    pub fn id(&self, kind: ObjKind, name: &str) -> Result<usize, SimError> {
        let not_found = || SimError::NameNotFound {
            kind: kind.name(),
            name: name.to_string(),
        };
        let c_name = CString::new(name).map_err(|_| not_found())?;
        // SAFETY: model valid, c_name NUL-terminated.
        let id = unsafe { ffi::mj_name2id(self.as_ptr(), kind.raw(), c_name.as_ptr()) };
        usize::try_from(id).map_err(|_| not_found())
    }

    /// Name of an object by id, if it has one.
    pub fn name(&self, kind: ObjKind, id: usize) -> Option<String> {
        let id = c_int::try_from(id).ok()?;
        // SAFETY: model valid; MuJoCo returns NULL for out-of-range ids.
        let p = unsafe { ffi::mj_id2name(self.as_ptr(), kind.raw(), id) };
        if p.is_null() {
            return None;
        }
        // SAFETY: non-null names point into the model's NUL-terminated names.
        Some(unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
    }

    fn int_at(&self, array: *const c_int, len: usize, index: usize) -> usize {
        assert!(index < len, "index {index} out of range {len}");
        // SAFETY: array has `len` entries (MuJoCo's model layout), index < len.
        unsafe { *array.add(index) as usize }
    }

    /// Address of a joint's first coordinate in `qpos`.
    pub fn joint_qpos_adr(&self, joint: usize) -> usize {
        self.int_at(self.raw().jnt_qposadr, self.raw().njnt as usize, joint)
    }
    /// Address of a joint's first degree of freedom in `qvel`.
    pub fn joint_dof_adr(&self, joint: usize) -> usize {
        self.int_at(self.raw().jnt_dofadr, self.raw().njnt as usize, joint)
    }
    /// Body a geom belongs to.
    pub fn geom_body(&self, geom: usize) -> usize {
        self.int_at(self.raw().geom_bodyid, self.ngeom(), geom)
    }
    /// Joint an actuator drives (its first transmission target).
    pub fn actuator_joint(&self, actuator: usize) -> usize {
        self.int_at(self.raw().actuator_trnid, 2 * self.nu(), 2 * actuator)
    }
    /// A camera's vertical field of view in degrees.
    pub fn camera_fovy(&self, camera: usize) -> f64 {
        assert!(camera < self.raw().ncam as usize);
        // SAFETY: cam_fovy has ncam entries.
        unsafe { *self.raw().cam_fovy.add(camera) }
    }
    /// Joint limits `[lo, hi]` (meaningful when the joint is limited).
    pub fn joint_range(&self, joint: usize) -> [f64; 2] {
        assert!(joint < self.raw().njnt as usize);
        // SAFETY: jnt_range has 2 * njnt entries.
        unsafe {
            let p = self.raw().jnt_range.add(2 * joint);
            [*p, *p.add(1)]
        }
    }
    /// Mean size of the model (`stat.extent`), used for clip planes.
    pub fn extent(&self) -> f64 {
        self.raw().stat.extent
    }
    /// Near and far clip planes, as fractions of the extent (`visual.map`).
    pub fn clip_planes(&self) -> (f32, f32) {
        let map = &self.raw().vis.map;
        let e = self.extent() as f32;
        (map.znear * e, map.zfar * e)
    }
}

/// One contact between two geoms (ids).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// First geom id.
    pub geom1: usize,
    /// Second geom id.
    pub geom2: usize,
    /// Signed distance (negative: penetration).
    pub dist: f64,
}

/// Simulation state (`mjData`) for one [`Model`], freed on drop.
#[derive(Debug)]
pub struct Data {
    ptr: NonNull<ffi::mjData>,
    model: Arc<Model>,
}

// SAFETY: mjData is heap memory owned exclusively by this value, with no
// thread affinity; moving it to another thread together with its Arc<Model>
// is sound. It is not Sync: all mutation goes through `&mut self`.
unsafe impl Send for Data {}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_makeData and is deleted exactly once,
        // while the model it was made for is still alive (we hold an Arc).
        unsafe { ffi::mj_deleteData(self.ptr.as_ptr()) }
    }
}

macro_rules! slice_getters {
    ($(#[$doc:meta] $name:ident, $name_mut:ident, $field:ident, $len:expr;)*) => {
        $(
            #[$doc]
            pub fn $name(&self) -> &[f64] {
                let len = $len(self.model.raw());
                // SAFETY: MuJoCo allocates `len` mjtNum for this array in mjData.
                unsafe { std::slice::from_raw_parts(self.raw().$field, len) }
            }
            #[$doc]
            pub fn $name_mut(&mut self) -> &mut [f64] {
                let len = $len(self.model.raw());
                // SAFETY: as above, and `&mut self` makes the borrow unique.
                unsafe { std::slice::from_raw_parts_mut(self.raw_mut().$field, len) }
            }
        )*
    };
}

impl Data {
    /// Allocates data for a model.
    pub fn new(model: Arc<Model>) -> Result<Data, SimError> {
        // SAFETY: the model pointer is valid.
        let raw = unsafe { ffi::mj_makeData(model.as_ptr()) };
        let ptr = NonNull::new(raw).ok_or(SimError::Allocation { what: "mjData" })?;
        Ok(Data { ptr, model })
    }

    /// The model this data belongs to.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    pub(crate) fn raw(&self) -> &ffi::mjData {
        // SAFETY: ptr valid for our lifetime.
        unsafe { self.ptr.as_ref() }
    }

    pub(crate) fn raw_mut(&mut self) -> &mut ffi::mjData {
        // SAFETY: ptr valid; `&mut self` gives exclusive access.
        unsafe { self.ptr.as_mut() }
    }

    pub(crate) fn as_mut_ptr(&mut self) -> *mut ffi::mjData {
        self.ptr.as_ptr()
    }

    /// Resets to the model's reference configuration (`qpos0`, zero velocity).
    pub fn reset(&mut self) {
        // SAFETY: model and data pointers valid and matching.
        unsafe { ffi::mj_resetData(self.model.as_ptr(), self.ptr.as_ptr()) }
    }

    /// One physics step (`mj_step`).
    pub fn step(&mut self) {
        // SAFETY: model and data pointers valid and matching.
        unsafe { ffi::mj_step(self.model.as_ptr(), self.ptr.as_ptr()) }
    }

    /// Recomputes derived quantities (`mj_forward`) without integrating.
    pub fn forward(&mut self) {
        // SAFETY: model and data pointers valid and matching.
        unsafe { ffi::mj_forward(self.model.as_ptr(), self.ptr.as_ptr()) }
    }

    /// Simulated time in seconds.
    pub fn time(&self) -> f64 {
        self.raw().time
    }

    slice_getters! {
        /// Generalised positions (`nq`).
        qpos, qpos_mut, qpos, |m: &ffi::mjModel| m.nq as usize;
        /// Generalised velocities (`nv`).
        qvel, qvel_mut, qvel, |m: &ffi::mjModel| m.nv as usize;
        /// Actuator controls (`nu`).
        ctrl, ctrl_mut, ctrl, |m: &ffi::mjModel| m.nu as usize;
        /// Bias forces (`nv`: Coriolis, centrifugal, gravity) of the last forward pass.
        qfrc_bias, qfrc_bias_mut, qfrc_bias, |m: &ffi::mjModel| m.nv as usize;
        /// Forces applied by the user in joint space (`nv`).
        qfrc_applied, qfrc_applied_mut, qfrc_applied, |m: &ffi::mjModel| m.nv as usize;
        /// Actuator forces (`nu`), valid after a step or forward.
        actuator_force, actuator_force_mut, actuator_force, |m: &ffi::mjModel| m.nu as usize;
    }

    fn vec3(&self, array: *const f64, count: usize, index: usize) -> [f64; 3] {
        assert!(index < count, "index {index} out of range {count}");
        // SAFETY: array holds 3 * count values; index < count.
        unsafe {
            let p = array.add(3 * index);
            [*p, *p.add(1), *p.add(2)]
        }
    }

    fn mat9(&self, array: *const f64, count: usize, index: usize) -> [f64; 9] {
        assert!(index < count, "index {index} out of range {count}");
        let mut out = [0.0; 9];
        // SAFETY: array holds 9 * count values; index < count.
        unsafe {
            let p = array.add(9 * index);
            for (k, v) in out.iter_mut().enumerate() {
                *v = *p.add(k);
            }
        }
        out
    }

    /// A body's frame origin in world coordinates.
    pub fn body_pos(&self, body: usize) -> [f64; 3] {
        let m = self.model.raw();
        self.vec3(self.raw().xpos, m.nbody as usize, body)
    }

    /// A body's orientation quaternion (w, x, y, z).
    pub fn body_quat(&self, body: usize) -> [f64; 4] {
        let m = self.model.raw();
        assert!(body < m.nbody as usize);
        // SAFETY: xquat holds 4 * nbody values.
        unsafe {
            let p = self.raw().xquat.add(4 * body);
            [*p, *p.add(1), *p.add(2), *p.add(3)]
        }
    }

    /// A body's world-from-body rotation (row major).
    pub fn body_mat(&self, body: usize) -> [f64; 9] {
        let m = self.model.raw();
        self.mat9(self.raw().xmat, m.nbody as usize, body)
    }

    /// A site's position in world coordinates.
    pub fn site_pos(&self, site: usize) -> [f64; 3] {
        let m = self.model.raw();
        self.vec3(self.raw().site_xpos, m.nsite as usize, site)
    }

    /// A site's world-from-site rotation (row major).
    pub fn site_mat(&self, site: usize) -> [f64; 9] {
        let m = self.model.raw();
        self.mat9(self.raw().site_xmat, m.nsite as usize, site)
    }

    /// A camera's position in world coordinates.
    pub fn camera_pos(&self, camera: usize) -> [f64; 3] {
        let m = self.model.raw();
        self.vec3(self.raw().cam_xpos, m.ncam as usize, camera)
    }

    /// A camera's world-from-camera rotation (row major; the camera looks
    /// along its -z axis with +y up).
    pub fn camera_mat(&self, camera: usize) -> [f64; 9] {
        let m = self.model.raw();
        self.mat9(self.raw().cam_xmat, m.ncam as usize, camera)
    }

    /// Translational (`jacp`) and rotational (`jacr`) Jacobians of a site,
    /// each `3 x nv` row major.
    pub fn jac_site(&self, site: usize, jacp: &mut [f64], jacr: &mut [f64]) {
        let m = self.model.raw();
        let nv = m.nv as usize;
        assert!(site < m.nsite as usize, "site {site} out of range");
        assert!(
            jacp.len() == 3 * nv && jacr.len() == 3 * nv,
            "Jacobians must be 3 x nv"
        );
        // SAFETY: pointers valid; buffers hold 3 * nv values each as required.
        unsafe {
            ffi::mj_jacSite(
                self.model.as_ptr(),
                self.ptr.as_ptr(),
                jacp.as_mut_ptr(),
                jacr.as_mut_ptr(),
                site as c_int,
            )
        }
    }

    /// Translational and rotational Jacobians of a body's frame origin.
    pub fn jac_body(&self, body: usize, jacp: &mut [f64], jacr: &mut [f64]) {
        let m = self.model.raw();
        let nv = m.nv as usize;
        assert!(body < m.nbody as usize, "body {body} out of range");
        assert!(
            jacp.len() == 3 * nv && jacr.len() == 3 * nv,
            "Jacobians must be 3 x nv"
        );
        // SAFETY: pointers valid; buffers hold 3 * nv values each as required.
        unsafe {
            ffi::mj_jacBody(
                self.model.as_ptr(),
                self.ptr.as_ptr(),
                jacp.as_mut_ptr(),
                jacr.as_mut_ptr(),
                body as c_int,
            )
        }
    }

    /// Number of active contacts.
    pub fn ncon(&self) -> usize {
        self.raw().ncon.max(0) as usize
    }

    /// The `i`-th active contact.
    pub fn contact(&self, i: usize) -> Contact {
        assert!(i < self.ncon(), "contact {i} out of range");
        // SAFETY: contact holds at least ncon entries.
        let c = unsafe { &*self.raw().contact.add(i) };
        Contact {
            geom1: c.geom1 as usize,
            geom2: c.geom2 as usize,
            dist: c.dist,
        }
    }

    /// Number of times MuJoCo flagged a numerical instability
    /// (`mjWARN_BADQACC`) since the last reset.
    pub fn instability_warnings(&self) -> i32 {
        // mjWARN_BADQACC is index 6 in mjtWarning.
        self.raw().warning[6].number
    }
}
