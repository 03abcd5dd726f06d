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

/// Why rendering failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The requested frame size is zero or beyond what the device allows.
    #[error("invalid frame size {width}x{height} (each side must be in 1..={max})")]
    InvalidSize { width: u32, height: u32, max: u32 },
    /// No wgpu adapter could be found.
    #[error("no wgpu adapter found (backends tried: {backends}): {reason}")]
    NoAdapter { backends: String, reason: String },
    /// The adapter refused to create a device.
    #[error("wgpu device request failed on adapter {adapter}: {reason}")]
    RequestDevice { adapter: String, reason: String },
    /// The output buffer has the wrong length.
    #[error("output buffer has {got} bytes, expected {expected} (width {width} x height {height} x 3)")]
    OutputLength {
        expected: usize,
        got: usize,
        width: u32,
        height: u32,
    },
    /// Mapping the readback buffer failed.
    #[error("reading the frame back from the device failed: {reason}")]
    Readback { reason: String },
}

/// Headless renderer with persistent GPU resources for one frame size.
pub struct Renderer {
    width: u32,
    height: u32,
    adapter_info: String,
}

impl Renderer {
    /// Creates a headless renderer (a real GPU if wgpu finds one, else Mesa's
    /// software Vulkan or GL).
    pub fn new(width: u32, height: u32) -> Result<Renderer, RenderError> {
        Ok(Renderer {
            width,
            height,
            adapter_info: String::from("skeleton"),
        })
    }

    /// Renders `scene` into `out` (`width * height * 3` bytes, RGB u8, row 0
    /// at the top).
    pub fn render(&mut self, scene: &Scene, out: &mut [u8]) -> Result<(), RenderError> {
        let _ = scene;
        let expected = self.width as usize * self.height as usize * 3;
        if out.len() != expected {
            return Err(RenderError::OutputLength {
                expected,
                got: out.len(),
                width: self.width,
                height: self.height,
            });
        }
        out.fill(0);
        Ok(())
    }

    /// The adapter in use: name, backend and device type.
    pub fn adapter_info(&self) -> String {
        self.adapter_info.clone()
    }

    /// Frame width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
}
