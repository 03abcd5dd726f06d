//! Offscreen rendering of a MuJoCo abstract scene with wgpu.
//!
//! The input is a flat list of primitive geoms in MuJoCo's conventions (what
//! `mjv_updateScene` produces, converted by `sim`), plus a camera; the output
//! is a tightly packed RGB u8 frame (`width * height * 3` bytes, row 0 at the
//! top). This crate knows nothing about MuJoCo itself.

/// Primitive shapes, with MuJoCo's size conventions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Shape {
    /// `size[0], size[1]`: half extents in x and y (0 means large); normal +z.
    Plane = 0,
    /// `size[0]`: radius.
    Sphere = 1,
    /// `size[0]`: radius, `size[1]`: half length of the cylinder part, along z.
    Capsule = 2,
    /// `size`: the three radii.
    Ellipsoid = 3,
    /// `size[0]`: radius, `size[1]`: half length along z.
    Cylinder = 4,
    /// `size`: half extents.
    Box = 5,
}

/// One geom of the scene, in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geom {
    pub shape: Shape,
    pub size: [f32; 3],
    /// Centre in world coordinates.
    pub pos: [f32; 3],
    /// World-from-geom rotation, row major (MuJoCo's `xmat`).
    pub mat: [f32; 9],
    /// Colour; alpha below 1 may be drawn opaque.
    pub rgba: [f32; 4],
}

/// A pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub pos: [f32; 3],
    /// Viewing direction (need not be normalised).
    pub forward: [f32; 3],
    /// Up direction (need not be normalised or orthogonal to `forward`).
    pub up: [f32; 3],
    /// Vertical field of view in degrees.
    pub fovy_deg: f32,
    pub znear: f32,
    pub zfar: f32,
}

/// What to draw.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    pub geoms: Vec<Geom>,
    pub camera: Option<Camera>,
}
