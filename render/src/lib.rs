//! Offscreen rendering of a MuJoCo abstract scene with wgpu.
//!
//! The input is a flat list of primitive geoms in MuJoCo's conventions (what
//! `mjv_updateScene` produces, converted by `sim`), plus a camera; the output
//! is a tightly packed RGB u8 frame (`width * height * 3` bytes, row 0 at the
//! top). This crate knows nothing about MuJoCo itself.
//!
//! Drawing: one unit mesh per primitive (sphere, hemisphere, cylinder, cube,
//! plane quad), instanced; a capsule is a cylinder and two hemispheres, an
//! ellipsoid a scaled sphere. Geoms outside the view are culled on the CPU,
//! and round ones smaller than a few pixels use coarser meshes. One render
//! pass with a depth test and back-face culling; Lambert shading per vertex
//! (as MuJoCo's fixed-function renderer) from a headlight and a fixed
//! overhead light plus ambient. Colours are written as given (linear, like
//! MuJoCo's renderer); alpha is ignored (opaque), except that alpha 0 geoms
//! are not drawn. The same scene gives the same bytes on the same adapter.
//!
//! Adapter: a real GPU first (Vulkan before GL), else Mesa's llvmpipe GL
//! before lavapipe Vulkan (faster here for small frames); `WGPU_BACKEND`
//! (`vulkan`, `gl`), `WGPU_ADAPTER_NAME` and `WGPU_POWER_PREF` override the
//! choice. Nothing is printed by this crate. (On Vulkan, Mesa's
//! device-select layer writes "XDG_RUNTIME_DIR is invalid" to stderr when
//! that variable is unset; setting it, or `NODEVICE_SELECT=1`, silences it.
//! The default choice on a machine without GPU device files never loads
//! Vulkan unless GL fails.)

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

pub mod bench;
mod geometry;
mod mesh;

use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

pub use geometry::{
    AMBIENT, HEADLIGHT_DIFFUSE, LARGE_PLANE_HALF_EXTENT, SUN_DIFFUSE, TO_SUN, default_camera,
};
use geometry::{Instance, InstanceLists, Uniforms};

use mesh::{MESH_KINDS, MeshSet, Vertex};

/// The colour of pixels no geom covers.
pub const BACKGROUND_RGB: [u8; 3] = [38, 51, 77];

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Instances the buffer holds before it first has to grow.
const INITIAL_INSTANCE_CAPACITY: usize = 256;

/// Why rendering failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The requested frame size is zero or beyond what the device allows.
    #[error("invalid frame size {width}x{height} (each side must be in 1..={max})")]
    InvalidSize { width: u32, height: u32, max: u32 },
    /// No wgpu adapter could be found.
    #[error("no wgpu adapter found (backends {backends}): {reason}")]
    NoAdapter { backends: String, reason: String },
    /// The adapter refused to create a device.
    #[error("wgpu device request failed on adapter {adapter}: {reason}")]
    RequestDevice { adapter: String, reason: String },
    /// The output buffer has the wrong length.
    #[error(
        "output buffer has {got} bytes, expected {expected} (width {width} x height {height} x 3)"
    )]
    OutputLength {
        expected: usize,
        got: usize,
        width: u32,
        height: u32,
    },
    /// The camera cannot be used (zero or non-finite direction, bad field of
    /// view or clip planes).
    #[error("invalid camera: {reason} ({camera:?})")]
    InvalidCamera {
        reason: &'static str,
        camera: Camera,
    },
    /// Mapping the readback buffer or waiting for the device failed.
    #[error("reading the frame back from the device failed: {reason}")]
    Readback { reason: String },
}

/// What the last frame drew, after culling and the choice of detail.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Mesh instances drawn (a capsule counts three).
    pub instances: u32,
    /// Triangles submitted (before back-face culling).
    pub triangles: u32,
}

/// Map state shared with the `map_async` callback.
const MAP_PENDING: u8 = 0;
const MAP_OK: u8 = 1;
const MAP_FAILED: u8 = 2;

/// Headless renderer with persistent GPU resources for one frame size.
///
/// Steady state allocates nothing of its own: textures, the readback buffer
/// and the instance buffer persist (the latter grows only when a scene has
/// more instances than ever before).
pub struct Renderer {
    width: u32,
    height: u32,
    adapter_info: String,
    /// Kept alive for as long as the device.
    _instance: wgpu::Instance,
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    bind_group_layout: wgpu::BindGroupLayout,
    bind_group: wgpu::BindGroup,
    vertex_buffer: wgpu::Buffer,
    index_buffer: wgpu::Buffer,
    mesh_ranges: [mesh::MeshRange; MESH_KINDS],
    /// Per-frame data: the uniforms, then the instances from
    /// [`INSTANCES_OFFSET`].
    frame_buffer: wgpu::Buffer,
    instance_capacity: usize,
    /// CPU image of the frame buffer, written with one `write_buffer`.
    frame_bytes: Vec<u8>,
    color_texture: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    readback_buffer: wgpu::Buffer,
    padded_bytes_per_row: u32,
    instance_lists: InstanceLists,
    map_state: Arc<AtomicU8>,
    last_frame: FrameStats,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("adapter", &self.adapter_info)
            .finish_non_exhaustive()
    }
}

fn describe_adapter(info: &wgpu::AdapterInfo) -> String {
    let mut text = format!("{} ({:?}, {:?}", info.name, info.backend, info.device_type);
    if !info.driver.is_empty() {
        text.push_str(", ");
        text.push_str(&info.driver);
    }
    if !info.driver_info.is_empty() {
        text.push(' ');
        text.push_str(&info.driver_info);
    }
    text.push(')');
    text
}

/// Where the instances start in the frame buffer: after the uniforms, at
/// an offset every device accepts for a uniform binding.
const INSTANCES_OFFSET: usize = 256;
const _: () = assert!(std::mem::size_of::<Uniforms>() <= INSTANCES_OFFSET);

/// The per-frame buffer for `capacity` instances and its bind group.
fn frame_buffer(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    capacity: usize,
) -> (wgpu::Buffer, wgpu::BindGroup) {
    let buffer = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("render frame data"),
        size: (INSTANCES_OFFSET + capacity * std::mem::size_of::<Instance>()) as u64,
        usage: wgpu::BufferUsages::UNIFORM
            | wgpu::BufferUsages::VERTEX
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("render uniforms"),
        layout,
        entries: &[wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &buffer,
                offset: 0,
                size: wgpu::BufferSize::new(std::mem::size_of::<Uniforms>() as u64),
            }),
        }],
    });
    (buffer, bind_group)
}

/// Whether this machine could have a hardware GPU at all: Linux GPU drivers
/// need a DRM render node or NVIDIA's device files.
fn hardware_gpu_possible() -> bool {
    let dri_render_node = std::fs::read_dir("/dev/dri").is_ok_and(|entries| {
        entries
            .filter_map(Result::ok)
            .any(|entry| entry.file_name().to_string_lossy().starts_with("renderD"))
    });
    dri_render_node || std::path::Path::new("/dev/nvidiactl").exists()
}

/// Preference among adapters, smaller first: hardware before software; on
/// hardware Vulkan before GL, in software GL (llvmpipe) before Vulkan
/// (lavapipe), which measured faster here for these small frames.
fn adapter_rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let device = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let software = info.device_type == wgpu::DeviceType::Cpu;
    let backend = match (info.backend, software) {
        (wgpu::Backend::Vulkan, false) | (wgpu::Backend::Gl, true) => 0,
        (wgpu::Backend::Gl, false) | (wgpu::Backend::Vulkan, true) => 1,
        _ => 2,
    };
    (device, backend)
}

fn instance_for(backends: wgpu::Backends) -> wgpu::Instance {
    let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    descriptor.backends = backends;
    wgpu::Instance::new(descriptor)
}

/// Which wgpu backend a [`Renderer`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// The best adapter of any backend (see the crate documentation).
    #[default]
    Auto,
    /// Vulkan only (a GPU's driver, or Mesa's lavapipe).
    Vulkan,
    /// OpenGL through EGL only (a GPU's driver, or Mesa's llvmpipe).
    Gl,
}

/// The best adapter of `backends` by [`adapter_rank`].
async fn best_adapter_of(
    backends: wgpu::Backends,
) -> Result<(wgpu::Instance, wgpu::Adapter), RenderError> {
    let instance = instance_for(backends);
    let adapter = instance
        .enumerate_adapters(backends)
        .await
        .into_iter()
        .min_by_key(|adapter| adapter_rank(&adapter.get_info()))
        .ok_or_else(|| RenderError::NoAdapter {
            backends: format!("{backends:?}"),
            reason: "none enumerated".into(),
        })?;
    Ok((instance, adapter))
}

/// Picks the adapter. `WGPU_ADAPTER_NAME` or `WGPU_BACKEND` (with
/// `WGPU_POWER_PREF`) decide when set. Otherwise the best of all adapters by
/// [`adapter_rank`]; on a machine with no GPU device files only GL is asked
/// first, since enumerating Vulkan there brings nothing but Mesa's
/// device-select layer complaining on stderr when `XDG_RUNTIME_DIR` is unset.
async fn select_adapter() -> Result<(wgpu::Instance, wgpu::Adapter), RenderError> {
    let no_adapter = |backends: wgpu::Backends, reason: String| RenderError::NoAdapter {
        backends: format!("{backends:?}"),
        reason,
    };
    // An empty WGPU_BACKEND counts as unset; one naming no backend is an
    // error that says so.
    let env_value = std::env::var("WGPU_BACKEND").unwrap_or_default();
    let env_backends = if env_value.trim().is_empty() {
        None
    } else {
        let backends = wgpu::Backends::from_comma_list(&env_value);
        if backends.is_empty() {
            return Err(RenderError::NoAdapter {
                backends: format!("WGPU_BACKEND={env_value:?}"),
                reason: "names no known backend (vulkan, gl)".into(),
            });
        }
        Some(backends)
    };
    if env_backends.is_some() || std::env::var_os("WGPU_ADAPTER_NAME").is_some() {
        let backends = env_backends.unwrap_or(wgpu::Backends::all());
        let instance = instance_for(backends);
        let adapter = wgpu::util::initialize_adapter_from_env_or_default(&instance, None)
            .await
            .map_err(|error| no_adapter(backends, error.to_string()))?;
        return Ok((instance, adapter));
    }
    let mut tries = vec![wgpu::Backends::VULKAN | wgpu::Backends::GL];
    if !hardware_gpu_possible() {
        tries = vec![wgpu::Backends::GL, wgpu::Backends::VULKAN];
    }
    let mut tried = wgpu::Backends::empty();
    for backends in tries {
        tried |= backends;
        if let Ok(found) = best_adapter_of(backends).await {
            return Ok(found);
        }
    }
    Err(no_adapter(
        tried,
        "none enumerated; without a GPU this needs Mesa's llvmpipe (Debian libegl-mesa0, \
         libgl1-mesa-dri) or lavapipe (mesa-vulkan-drivers)"
            .into(),
    ))
}

impl Renderer {
    /// Creates a headless renderer (a real GPU if wgpu finds one, else Mesa's
    /// software Vulkan or GL) for frames of `width` x `height` pixels.
    pub fn new(width: u32, height: u32) -> Result<Renderer, RenderError> {
        Self::with_backend(width, height, BackendChoice::Auto)
    }

    /// [`Renderer::new`] on a given backend ([`BackendChoice::Auto`] is
    /// `new`'s choice, environment variables included; the others ignore
    /// `WGPU_BACKEND`). Mainly for comparing backends.
    pub fn with_backend(
        width: u32,
        height: u32,
        backend: BackendChoice,
    ) -> Result<Renderer, RenderError> {
        pollster::block_on(Self::new_async(width, height, backend))
    }

    async fn new_async(
        width: u32,
        height: u32,
        backend: BackendChoice,
    ) -> Result<Renderer, RenderError> {
        if width == 0 || height == 0 {
            return Err(RenderError::InvalidSize {
                width,
                height,
                max: wgpu::Limits::downlevel_webgl2_defaults().max_texture_dimension_2d,
            });
        }
        let (instance, adapter) = match backend {
            BackendChoice::Auto => select_adapter().await?,
            BackendChoice::Vulkan => best_adapter_of(wgpu::Backends::VULKAN).await?,
            BackendChoice::Gl => best_adapter_of(wgpu::Backends::GL).await?,
        };
        let adapter_info = describe_adapter(&adapter.get_info());
        let limits = wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits());
        let max = limits.max_texture_dimension_2d;
        if width > max || height > max {
            return Err(RenderError::InvalidSize { width, height, max });
        }
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("render"),
                required_features: wgpu::Features::empty(),
                required_limits: limits,
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|error| RenderError::RequestDevice {
                adapter: adapter_info.clone(),
                reason: error.to_string(),
            })?;

        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("render shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let bind_group_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("render uniforms"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("render"),
            bind_group_layouts: &[Some(&bind_group_layout)],
            immediate_size: 0,
        });
        let vertex_attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        let instance_attributes = wgpu::vertex_attr_array![
            2 => Float32x4, 3 => Float32x4, 4 => Float32x4,
            5 => Float32x4, 6 => Float32x4, 7 => Float32x4,
            8 => Float32x4
        ];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("render"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[
                    Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &vertex_attributes,
                    }),
                    Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Instance>() as u64,
                        step_mode: wgpu::VertexStepMode::Instance,
                        attributes: &instance_attributes,
                    }),
                ],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: COLOR_FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });

        let meshes = MeshSet::build();
        let vertex_buffer = wgpu::util::DeviceExt::create_buffer_init(
            &device,
            &wgpu::util::BufferInitDescriptor {
                label: Some("render mesh vertices"),
                contents: bytemuck::cast_slice(&meshes.vertices),
                usage: wgpu::BufferUsages::VERTEX,
            },
        );
        // Pad the u16 index list to a multiple of 4 bytes.
        let mut indices = meshes.indices.clone();
        if indices.len() % 2 == 1 {
            indices.push(0);
        }
        let index_buffer = wgpu::util::DeviceExt::create_buffer_init(
            &device,
            &wgpu::util::BufferInitDescriptor {
                label: Some("render mesh indices"),
                contents: bytemuck::cast_slice(&indices),
                usage: wgpu::BufferUsages::INDEX,
            },
        );

        let extent = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let color_texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("render colour"),
            size: extent,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: COLOR_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let depth_texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("render depth"),
            size: extent,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let color_view = color_texture.create_view(&Default::default());
        let depth_view = depth_texture.create_view(&Default::default());
        let padded_bytes_per_row = (width * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback_buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render readback"),
            size: u64::from(padded_bytes_per_row) * u64::from(height),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });

        let (frame_buffer, bind_group) =
            frame_buffer(&device, &bind_group_layout, INITIAL_INSTANCE_CAPACITY);
        Ok(Renderer {
            width,
            height,
            adapter_info,
            _instance: instance,
            frame_buffer,
            instance_capacity: INITIAL_INSTANCE_CAPACITY,
            frame_bytes: Vec::with_capacity(
                INSTANCES_OFFSET + INITIAL_INSTANCE_CAPACITY * std::mem::size_of::<Instance>(),
            ),
            device,
            queue,
            pipeline,
            bind_group_layout,
            bind_group,
            vertex_buffer,
            index_buffer,
            mesh_ranges: meshes.ranges,
            color_texture,
            color_view,
            depth_view,
            readback_buffer,
            padded_bytes_per_row,
            instance_lists: InstanceLists::default(),
            map_state: Arc::new(AtomicU8::new(MAP_PENDING)),
            last_frame: FrameStats::default(),
        })
    }

    /// Renders `scene` into `out` (`width * height * 3` bytes, RGB u8, row 0
    /// at the top). A scene without a camera uses [`default_camera`].
    pub fn render(&mut self, scene: &Scene, out: &mut [u8]) -> Result<(), RenderError> {
        let expected = self.width as usize * self.height as usize * 3;
        if out.len() != expected {
            return Err(RenderError::OutputLength {
                expected,
                got: out.len(),
                width: self.width,
                height: self.height,
            });
        }
        let camera = scene.camera.unwrap_or_else(default_camera);
        let uniforms = self.camera_uniforms(&camera)?;
        let view = geometry::View::new(&camera, self.width, self.height).ok_or(
            RenderError::InvalidCamera {
                reason: "forward is zero",
                camera,
            },
        )?;

        self.instance_lists.clear();
        for geom in &scene.geoms {
            self.instance_lists.push_geom(geom, &view);
        }
        let mut instance_ranges: [std::ops::Range<u32>; MESH_KINDS] = Default::default();
        let instance_size = std::mem::size_of::<Instance>();
        self.frame_bytes.clear();
        self.frame_bytes
            .extend_from_slice(bytemuck::bytes_of(&uniforms));
        self.frame_bytes.resize(INSTANCES_OFFSET, 0);
        for (range, list) in instance_ranges.iter_mut().zip(&self.instance_lists.lists) {
            let start = ((self.frame_bytes.len() - INSTANCES_OFFSET) / instance_size) as u32;
            self.frame_bytes
                .extend_from_slice(bytemuck::cast_slice(list));
            *range = start..start + list.len() as u32;
        }
        let instance_count = (self.frame_bytes.len() - INSTANCES_OFFSET) / instance_size;
        self.last_frame = FrameStats {
            instances: instance_count as u32,
            triangles: self
                .mesh_ranges
                .iter()
                .zip(&instance_ranges)
                .map(|(mesh, instances)| mesh.index_count / 3 * instances.len() as u32)
                .sum(),
        };
        if instance_count > self.instance_capacity {
            self.instance_capacity = instance_count.next_power_of_two();
            (self.frame_buffer, self.bind_group) = frame_buffer(
                &self.device,
                &self.bind_group_layout,
                self.instance_capacity,
            );
        }
        self.queue
            .write_buffer(&self.frame_buffer, 0, &self.frame_bytes);

        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("render frame"),
            });
        {
            let [r, g, b] = BACKGROUND_RGB.map(|c| f64::from(c) / 255.0);
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("render frame"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &self.color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a: 1.0 }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if instance_count > 0 {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.set_vertex_buffer(0, self.vertex_buffer.slice(..));
                pass.set_vertex_buffer(1, self.frame_buffer.slice(INSTANCES_OFFSET as u64..));
                pass.set_index_buffer(self.index_buffer.slice(..), wgpu::IndexFormat::Uint16);
                for (mesh, instances) in
                    self.mesh_ranges.iter().zip(instance_ranges.iter().cloned())
                {
                    if instances.is_empty() {
                        continue;
                    }
                    let indices = mesh.first_index..mesh.first_index + mesh.index_count;
                    pass.draw_indexed(indices, mesh.base_vertex, instances);
                }
            }
        }
        encoder.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.color_texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.readback_buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_bytes_per_row),
                    rows_per_image: Some(self.height),
                },
            },
            wgpu::Extent3d {
                width: self.width,
                height: self.height,
                depth_or_array_layers: 1,
            },
        );
        let submission = self.queue.submit(Some(encoder.finish()));
        self.read_back(submission, out)
    }

    fn camera_uniforms(&self, camera: &Camera) -> Result<Uniforms, RenderError> {
        let invalid = |reason| RenderError::InvalidCamera {
            reason,
            camera: *camera,
        };
        let scalars = [camera.fovy_deg, camera.znear, camera.zfar];
        let mut numbers = camera
            .pos
            .iter()
            .chain(&camera.forward)
            .chain(&camera.up)
            .chain(&scalars);
        if !numbers.all(|x| x.is_finite()) {
            return Err(invalid("a number is not finite"));
        }
        if !(camera.fovy_deg > 0.0 && camera.fovy_deg < 180.0) {
            return Err(invalid("fovy_deg must be in (0, 180)"));
        }
        if !(camera.znear > 0.0 && camera.zfar > camera.znear) {
            return Err(invalid("need 0 < znear < zfar"));
        }
        let aspect = self.width as f32 / self.height as f32;
        geometry::uniforms(camera, aspect).ok_or_else(|| invalid("forward is zero"))
    }

    /// Waits for `submission`, maps the readback buffer and copies RGB into
    /// `out`.
    fn read_back(
        &mut self,
        submission: wgpu::SubmissionIndex,
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        self.map_state.store(MAP_PENDING, Ordering::Release);
        let state = Arc::clone(&self.map_state);
        self.readback_buffer
            .map_async(wgpu::MapMode::Read, .., move |result| {
                let value = if result.is_ok() { MAP_OK } else { MAP_FAILED };
                state.store(value, Ordering::Release);
            });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map_err(|error| RenderError::Readback {
                reason: error.to_string(),
            })?;
        if self.map_state.load(Ordering::Acquire) == MAP_PENDING {
            // The submission is done; the map callback may need one more poll.
            self.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|error| RenderError::Readback {
                    reason: error.to_string(),
                })?;
        }
        match self.map_state.load(Ordering::Acquire) {
            MAP_OK => {}
            MAP_FAILED => {
                return Err(RenderError::Readback {
                    reason: "map_async reported an error".into(),
                });
            }
            _ => {
                return Err(RenderError::Readback {
                    reason: "the buffer was not mapped after the device was idle".into(),
                });
            }
        }
        let copied = match self.readback_buffer.get_mapped_range(..) {
            Ok(mapped) => {
                let row_bytes = self.width as usize * 3;
                for (out_row, padded_row) in out
                    .chunks_exact_mut(row_bytes)
                    .zip(mapped.chunks_exact(self.padded_bytes_per_row as usize))
                {
                    for (rgb, rgba) in out_row.chunks_exact_mut(3).zip(padded_row.chunks_exact(4)) {
                        rgb.copy_from_slice(&rgba[..3]);
                    }
                }
                Ok(())
            }
            Err(error) => Err(RenderError::Readback {
                reason: error.to_string(),
            }),
        };
        // Unmapped on every path, so the next frame can map it again.
        self.readback_buffer.unmap();
        copied
    }

    /// What the last [`Renderer::render`] drew.
    pub fn last_frame_stats(&self) -> FrameStats {
        self.last_frame
    }

    /// The adapter in use: name, backend, device type and driver.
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
