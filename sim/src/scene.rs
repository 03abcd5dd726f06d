//! From MuJoCo's abstract visualisation (`mjv_updateScene`) to a
//! [`render::Scene`]: primitive geoms with size, pose and colour, and the
//! pose of one model camera. Buffers are allocated once; [`SceneBuilder::update`]
//! allocates nothing.

use std::mem::MaybeUninit;

use crate::SimError;
use crate::ffi;
use crate::mujoco::{Data, Model, ObjKind};

/// Upper bound on geoms MuJoCo may emit per frame.
const MAX_GEOMS: usize = 256;

/// Builds a [`render::Scene`] for one model camera.
pub struct SceneBuilder {
    option: ffi::mjvOption,
    perturb: ffi::mjvPerturb,
    camera: ffi::mjvCamera,
    scene: Box<ffi::mjvScene>,
    camera_id: usize,
    fovy_deg: f32,
    clip: (f32, f32),
    out: render::Scene,
}

impl Drop for SceneBuilder {
    fn drop(&mut self) {
        // SAFETY: the scene was allocated by mjv_makeScene and is freed once.
        unsafe { ffi::mjv_freeScene(&mut *self.scene) }
    }
}

// SAFETY: the mjvScene buffers are heap memory owned by this value with no
// thread affinity (mjv_* functions need no GL context).
unsafe impl Send for SceneBuilder {}

impl SceneBuilder {
    /// Prepares the abstract scene for `model`, viewed from the named camera.
    pub fn new(model: &Model, camera_name: &str) -> Result<SceneBuilder, SimError> {
        let camera_id = model.id(ObjKind::Camera, camera_name)?;
        let mut option = MaybeUninit::<ffi::mjvOption>::uninit();
        let mut perturb = MaybeUninit::<ffi::mjvPerturb>::uninit();
        let mut camera = MaybeUninit::<ffi::mjvCamera>::uninit();
        let mut scene: Box<MaybeUninit<ffi::mjvScene>> = Box::new_uninit();
        // SAFETY: the mjv_default* functions initialise every field of the
        // structs they are given; mjv_makeScene then allocates the scene's
        // buffers for `model` (it reports allocation failure through
        // mju_error, which aborts).
        let (option, perturb, mut camera, scene) = unsafe {
            ffi::mjv_defaultOption(option.as_mut_ptr());
            ffi::mjv_defaultPerturb(perturb.as_mut_ptr());
            ffi::mjv_defaultCamera(camera.as_mut_ptr());
            ffi::mjv_defaultScene(scene.as_mut_ptr());
            let mut scene = scene.assume_init();
            ffi::mjv_makeScene(model.as_ptr(), &mut *scene, MAX_GEOMS as i32);
            (
                option.assume_init(),
                perturb.assume_init(),
                camera.assume_init(),
                scene,
            )
        };
        camera.type_ = ffi::mjtCamera__mjCAMERA_FIXED as i32;
        camera.fixedcamid = camera_id as i32;
        Ok(SceneBuilder {
            option,
            perturb,
            camera,
            scene,
            camera_id,
            fovy_deg: model.camera_fovy(camera_id) as f32,
            clip: model.clip_planes(),
            out: render::Scene {
                geoms: Vec::with_capacity(MAX_GEOMS),
                camera: None,
            },
        })
    }

    /// The model camera this builder views from.
    pub fn camera_id(&self) -> usize {
        self.camera_id
    }

    /// Updates the scene from `data` (its kinematics must be current, i.e.
    /// after `mj_step` or `mj_forward`) and returns it.
    pub fn update(&mut self, data: &mut Data) -> &render::Scene {
        let catmask = (ffi::mjtCatBit__mjCAT_STATIC | ffi::mjtCatBit__mjCAT_DYNAMIC) as i32;
        let model_ptr = data.model().as_ptr();
        // SAFETY: model and data match; option, perturb, camera and scene are
        // initialised and owned by self; mjv_updateScene writes at most
        // maxgeom geoms into the scene's buffer.
        unsafe {
            ffi::mjv_updateScene(
                model_ptr,
                data.as_mut_ptr(),
                &self.option,
                &self.perturb,
                &mut self.camera,
                catmask,
                &mut *self.scene,
            );
        }
        let ngeom = (self.scene.ngeom.max(0) as usize).min(MAX_GEOMS);
        // SAFETY: after mjv_updateScene the first ngeom entries are written.
        let geoms = unsafe { std::slice::from_raw_parts(self.scene.geoms, ngeom) };
        self.out.geoms.clear();
        for g in geoms {
            let shape = match g.type_ as u32 {
                ffi::mjtGeom__mjGEOM_PLANE => render::Shape::Plane,
                ffi::mjtGeom__mjGEOM_SPHERE => render::Shape::Sphere,
                ffi::mjtGeom__mjGEOM_CAPSULE => render::Shape::Capsule,
                ffi::mjtGeom__mjGEOM_ELLIPSOID => render::Shape::Ellipsoid,
                ffi::mjtGeom__mjGEOM_CYLINDER => render::Shape::Cylinder,
                ffi::mjtGeom__mjGEOM_BOX => render::Shape::Box,
                _ => continue,
            };
            // mjvGeom stores capsules and cylinders as (r, r, half length);
            // render::Shape wants (r, half length) (size[2] repeats it).
            let size = match shape {
                render::Shape::Capsule | render::Shape::Cylinder => {
                    [g.size[0], g.size[2], g.size[2]]
                }
                _ => g.size,
            };
            self.out.geoms.push(render::Geom {
                shape,
                size,
                pos: g.pos,
                mat: g.mat,
                rgba: g.rgba,
            });
        }
        // Camera pose from the model camera's current frame (follows
        // tracking cameras such as the walker's).
        let pos = data.camera_pos(self.camera_id);
        let m = data.camera_mat(self.camera_id);
        let f = |v: f64| v as f32;
        self.out.camera = Some(render::Camera {
            pos: [f(pos[0]), f(pos[1]), f(pos[2])],
            // The camera looks along its -z axis, +y is up.
            forward: [f(-m[2]), f(-m[5]), f(-m[8])],
            up: [f(m[1]), f(m[4]), f(m[7])],
            fovy_deg: self.fovy_deg,
            znear: self.clip.0,
            zfar: self.clip.1,
        });
        &self.out
    }

    /// The last scene built.
    pub fn scene(&self) -> &render::Scene {
        &self.out
    }
}
