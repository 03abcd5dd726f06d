//! CPU-side maths: camera matrices and geoms turned into mesh instances.

use crate::mesh::{MESH_KINDS, MeshKind};
use crate::{Camera, Geom, Shape};

/// Half extent drawn for a plane whose size is 0 (MuJoCo: infinite).
pub const LARGE_PLANE_HALF_EXTENT: f32 = 10.0;

/// Smallest scale used, so a zero size gives no division by zero in the
/// normal matrix.
const MIN_SCALE: f32 = 1e-6;

/// One drawn mesh instance: the affine world-from-unit-mesh transform and
/// the matrix for its normals, as rows, plus the colour.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Instance {
    /// Rows of `[R * diag(scale) | translation]`.
    pub(crate) world_from_mesh: [[f32; 4]; 3],
    /// Rows of `R * diag(1 / scale)` (w unused).
    pub(crate) normal_matrix: [[f32; 4]; 3],
    pub(crate) rgba: [f32; 4],
}

/// Per-frame constants, matching `Uniforms` in the shader.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Uniforms {
    /// Clip from world, column major.
    pub(crate) clip_from_world: [[f32; 4]; 4],
    /// Unit vector from the surface towards the headlight (the camera's
    /// backward direction).
    pub(crate) to_headlight: [f32; 4],
    /// Unit vector from the surface towards the fixed overhead light.
    pub(crate) to_sun: [f32; 4],
    /// Ambient, headlight diffuse, overhead diffuse, unused.
    pub(crate) light_weights: [f32; 4],
}

/// Ambient light fraction.
pub const AMBIENT: f32 = 0.3;
/// Diffuse weight of the headlight (shines along the view direction).
pub const HEADLIGHT_DIFFUSE: f32 = 0.4;
/// Diffuse weight of the fixed directional light from above.
pub const SUN_DIFFUSE: f32 = 0.4;
/// Direction from the scene towards the fixed light (world, not normalised).
pub const TO_SUN: [f32; 3] = [0.3, -0.4, 1.0];

/// The camera used when a scene has none: 2 m in front of (−y) and 1.2 m
/// above the origin, looking at the origin.
pub fn default_camera() -> Camera {
    Camera {
        pos: [0.0, -2.0, 1.2],
        forward: [0.0, 2.0, -1.2],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 45.0,
        znear: 0.01,
        zfar: 20.0,
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: [f32; 3]) -> Option<[f32; 3]> {
    let length = dot(a, a).sqrt();
    (length > 1e-12 && length.is_finite()).then(|| a.map(|x| x / length))
}

/// The camera's orthonormal frame: (right, up, forward), or `None` when
/// `forward` is zero or not finite.
pub(crate) fn camera_basis(camera: &Camera) -> Option<([f32; 3], [f32; 3], [f32; 3])> {
    let forward = normalize(camera.forward)?;
    let right = normalize(cross(forward, camera.up))
        // `up` parallel to `forward`: any perpendicular will do.
        .or_else(|| normalize(cross(forward, [0.0, 0.0, 1.0])))
        .or_else(|| normalize(cross(forward, [0.0, 1.0, 0.0])))?;
    let up = cross(right, forward);
    Some((right, up, forward))
}

/// Clip-from-world matrix (column major) for a right-handed view with depth
/// in [0, 1] (wgpu's convention).
pub(crate) fn clip_from_world(
    camera: &Camera,
    aspect: f32,
    basis: ([f32; 3], [f32; 3], [f32; 3]),
) -> [[f32; 4]; 4] {
    let (right, up, forward) = basis;
    let back = forward.map(|x| -x);
    // View-from-world rows.
    let view = [
        [right[0], right[1], right[2], -dot(right, camera.pos)],
        [up[0], up[1], up[2], -dot(up, camera.pos)],
        [back[0], back[1], back[2], -dot(back, camera.pos)],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let focal = 1.0 / (camera.fovy_deg.to_radians() * 0.5).tan();
    let (near, far) = (camera.znear, camera.zfar);
    // Clip-from-view rows.
    let projection = [
        [focal / aspect, 0.0, 0.0, 0.0],
        [0.0, focal, 0.0, 0.0],
        [0.0, 0.0, far / (near - far), near * far / (near - far)],
        [0.0, 0.0, -1.0, 0.0],
    ];
    let mut columns = [[0.0f32; 4]; 4];
    for (row, projection_row) in projection.iter().enumerate() {
        for (column, out_column) in columns.iter_mut().enumerate() {
            out_column[row] = (0..4).map(|k| projection_row[k] * view[k][column]).sum();
        }
    }
    columns
}

/// Per-frame constants for `camera` at the given aspect ratio.
pub(crate) fn uniforms(camera: &Camera, aspect: f32) -> Option<Uniforms> {
    let basis = camera_basis(camera)?;
    let forward = basis.2;
    let to_sun = normalize(TO_SUN).unwrap_or([0.0, 0.0, 1.0]);
    Some(Uniforms {
        clip_from_world: clip_from_world(camera, aspect, basis),
        to_headlight: [-forward[0], -forward[1], -forward[2], 0.0],
        to_sun: [to_sun[0], to_sun[1], to_sun[2], 0.0],
        light_weights: [AMBIENT, HEADLIGHT_DIFFUSE, SUN_DIFFUSE, 0.0],
    })
}

fn instance(mat: &[f32; 9], pos: [f32; 3], scale: [f32; 3], rgba: [f32; 4]) -> Instance {
    let scale = scale.map(|s| s.abs().max(MIN_SCALE));
    let mut world_from_mesh = [[0.0f32; 4]; 3];
    let mut normal_matrix = [[0.0f32; 4]; 3];
    for row in 0..3 {
        for column in 0..3 {
            let r = mat[3 * row + column];
            world_from_mesh[row][column] = r * scale[column];
            normal_matrix[row][column] = r / scale[column];
        }
        world_from_mesh[row][3] = pos[row];
    }
    Instance {
        world_from_mesh,
        normal_matrix,
        rgba: rgba.map(|c| c.clamp(0.0, 1.0)),
    }
}

/// Round geoms whose radius on screen is below this many pixels are drawn
/// with the coarse meshes (see `mesh::COARSE`).
pub(crate) const COARSE_BELOW_PIXELS: f32 = 6.0;

/// What the camera sees, for culling and choosing the level of detail.
#[derive(Debug, Clone, Copy)]
pub(crate) struct View {
    pos: [f32; 3],
    right: [f32; 3],
    up: [f32; 3],
    forward: [f32; 3],
    /// Tangents of the half fields of view.
    tan_x: f32,
    tan_y: f32,
    /// 1 / cos of the half fields of view: distance scale of the side planes.
    sec_x: f32,
    sec_y: f32,
    znear: f32,
    zfar: f32,
    /// Pixels per metre at a depth of 1 m.
    pixels_per_unit: f32,
}

impl View {
    /// `None` when the camera's direction is zero or not finite.
    pub(crate) fn new(camera: &Camera, width: u32, height: u32) -> Option<View> {
        let (right, up, forward) = camera_basis(camera)?;
        let tan_y = (camera.fovy_deg.to_radians() * 0.5).tan();
        let tan_x = tan_y * width as f32 / height as f32;
        Some(View {
            pos: camera.pos,
            right,
            up,
            forward,
            tan_x,
            tan_y,
            sec_x: (1.0 + tan_x * tan_x).sqrt(),
            sec_y: (1.0 + tan_y * tan_y).sqrt(),
            znear: camera.znear,
            zfar: camera.zfar,
            pixels_per_unit: height as f32 / (2.0 * tan_y),
        })
    }

    /// Whether a sphere of `radius` around `centre` can be in view
    /// (conservative), and if so its radius in pixels at its nearest point.
    fn screen_radius(&self, centre: [f32; 3], radius: f32, round_radius: f32) -> Option<f32> {
        let offset = sub(centre, self.pos);
        let (x, y, z) = (
            dot(offset, self.right),
            dot(offset, self.up),
            dot(offset, self.forward),
        );
        let outside = z + radius < self.znear
            || z - radius > self.zfar
            || (x.abs() - self.tan_x * z) > radius * self.sec_x
            || (y.abs() - self.tan_y * z) > radius * self.sec_y;
        if outside {
            return None;
        }
        let nearest = (z - radius).max(self.znear);
        Some(round_radius * self.pixels_per_unit / nearest)
    }
}

/// Instances per mesh kind, reused from frame to frame.
#[derive(Default)]
pub(crate) struct InstanceLists {
    pub(crate) lists: [Vec<Instance>; MESH_KINDS],
}

impl InstanceLists {
    pub(crate) fn clear(&mut self) {
        self.lists.iter_mut().for_each(Vec::clear);
    }

    /// Total instance count.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.lists.iter().map(Vec::len).sum()
    }

    /// Culls one mesh instance against `view` and files it under its mesh,
    /// coarse when it is small on screen.
    fn push(&mut self, view: &View, kind: MeshKind, instance: Instance, scale: [f32; 3]) {
        let [a, b, c] = scale.map(f32::abs);
        let (bound, round) = match kind {
            MeshKind::Sphere | MeshKind::Hemisphere => (a.max(b).max(c), a.max(b).max(c)),
            MeshKind::Cylinder => {
                let radius = a.max(b);
                ((radius * radius + c * c).sqrt(), radius)
            }
            MeshKind::Cube => ((a * a + b * b + c * c).sqrt(), f32::INFINITY),
            _ => ((a * a + b * b).sqrt(), f32::INFINITY),
        };
        let centre = [0, 1, 2].map(|row| instance.world_from_mesh[row][3]);
        let Some(pixels) = view.screen_radius(centre, bound, round) else {
            return;
        };
        let kind = if pixels < COARSE_BELOW_PIXELS {
            kind.coarse()
        } else {
            kind
        };
        self.lists[kind as usize].push(instance);
    }

    /// Appends the instances that draw `geom`, leaving out those `view`
    /// cannot see. Fully transparent geoms (alpha 0) and geoms with
    /// non-finite numbers are not drawn.
    pub(crate) fn push_geom(&mut self, geom: &Geom, view: &View) {
        let finite = geom
            .size
            .iter()
            .chain(&geom.pos)
            .chain(&geom.mat)
            .chain(&geom.rgba)
            .all(|x| x.is_finite());
        if !finite || geom.rgba[3] <= 0.0 {
            return;
        }
        let [a, b, c] = geom.size;
        let rgba = geom.rgba;
        let mut push = |kind: MeshKind, mat: &[f32; 9], pos: [f32; 3], scale: [f32; 3]| {
            self.push(view, kind, instance(mat, pos, scale, rgba), scale);
        };
        let mat = &geom.mat;
        match geom.shape {
            Shape::Plane => {
                let half = |s: f32| if s > 0.0 { s } else { LARGE_PLANE_HALF_EXTENT };
                push(MeshKind::Quad, mat, geom.pos, [half(a), half(b), 1.0]);
            }
            Shape::Sphere => push(MeshKind::Sphere, mat, geom.pos, [a, a, a]),
            Shape::Ellipsoid => push(MeshKind::Sphere, mat, geom.pos, [a, b, c]),
            Shape::Cylinder => push(MeshKind::Cylinder, mat, geom.pos, [a, a, b]),
            Shape::Box => push(MeshKind::Cube, mat, geom.pos, [a, b, c]),
            Shape::Capsule => {
                push(MeshKind::Cylinder, mat, geom.pos, [a, a, b]);
                let axis = [mat[2], mat[5], mat[8]];
                let offset = axis.map(|x| x * b);
                let top = [0, 1, 2].map(|k| geom.pos[k] + offset[k]);
                let bottom = sub(geom.pos, offset);
                push(MeshKind::Hemisphere, mat, top, [a, a, a]);
                // The bottom cap: the hemisphere turned upside down by half a
                // turn about the geom's x axis (a rotation, so the winding and
                // the culling stay right).
                let m = mat;
                let flipped = [m[0], -m[1], -m[2], m[3], -m[4], -m[5], m[6], -m[7], -m[8]];
                push(MeshKind::Hemisphere, &flipped, bottom, [a, a, a]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transform(m: &[[f32; 4]; 4], p: [f32; 3]) -> [f32; 3] {
        let clip: Vec<f32> = (0..4)
            .map(|row| (0..3).map(|k| m[k][row] * p[k]).sum::<f32>() + m[3][row])
            .collect();
        [clip[0] / clip[3], clip[1] / clip[3], clip[2] / clip[3]]
    }

    #[test]
    fn projection_maps_the_view_axis_and_depth_range() {
        let camera = Camera {
            pos: [1.0, 2.0, 3.0],
            forward: [0.0, 0.0, -2.0],
            up: [0.0, 1.0, 0.0],
            fovy_deg: 90.0,
            znear: 0.5,
            zfar: 10.0,
        };
        let basis = camera_basis(&camera).unwrap();
        let m = clip_from_world(&camera, 2.0, basis);
        let centre_near = transform(&m, [1.0, 2.0, 2.5]);
        assert!(centre_near[0].abs() < 1e-6 && centre_near[1].abs() < 1e-6);
        assert!(centre_near[2].abs() < 1e-5);
        let centre_far = transform(&m, [1.0, 2.0, -7.0]);
        assert!((centre_far[2] - 1.0).abs() < 1e-5);
        // 90 degrees vertical: a point 1 m up at 1 m distance is at the top
        // edge; with aspect 2, 2 m right at 1 m distance is at the right edge.
        let top = transform(&m, [1.0, 3.0, 2.0]);
        assert!((top[1] - 1.0).abs() < 1e-5, "{top:?}");
        let right = transform(&m, [3.0, 2.0, 2.0]);
        assert!((right[0] - 1.0).abs() < 1e-5, "{right:?}");
    }

    #[test]
    fn up_parallel_to_forward_still_gives_a_basis() {
        let mut camera = default_camera();
        camera.forward = [0.0, 0.0, -1.0];
        camera.up = [0.0, 0.0, 1.0];
        let (right, up, forward) = camera_basis(&camera).unwrap();
        assert!(dot(right, forward).abs() < 1e-6 && dot(up, forward).abs() < 1e-6);
        camera.forward = [0.0, 0.0, 0.0];
        assert!(camera_basis(&camera).is_none());
    }

    /// Looks down at the origin from 10 m, 90 degrees, 128 x 128 pixels.
    fn overhead_view() -> View {
        let camera = Camera {
            pos: [0.0, 0.0, 10.0],
            forward: [0.0, 0.0, -1.0],
            up: [0.0, 1.0, 0.0],
            fovy_deg: 90.0,
            znear: 0.1,
            zfar: 100.0,
        };
        View::new(&camera, 128, 128).unwrap()
    }

    /// The instances of `kind`, fine and coarse.
    fn of(lists: &InstanceLists, kind: MeshKind) -> Vec<Instance> {
        let mut all = lists.lists[kind as usize].clone();
        if kind.coarse() != kind {
            all.extend_from_slice(&lists.lists[kind.coarse() as usize]);
        }
        all
    }

    fn sphere_at(pos: [f32; 3], radius: f32) -> Geom {
        Geom {
            shape: Shape::Sphere,
            size: [radius, 0.0, 0.0],
            pos,
            mat: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            rgba: [1.0; 4],
        }
    }

    #[test]
    fn small_round_geoms_get_the_coarse_mesh() {
        let view = overhead_view();
        let mut lists = InstanceLists::default();
        // 64 pixels per metre at 1 m depth: a 0.5 m sphere at 10 m is 3.2
        // pixels, a 2 m one 12.8 (nearest point at 8 m: 16).
        lists.push_geom(&sphere_at([0.0; 3], 0.5), &view);
        lists.push_geom(&sphere_at([0.0; 3], 2.0), &view);
        assert_eq!(lists.lists[MeshKind::CoarseSphere as usize].len(), 1);
        assert_eq!(lists.lists[MeshKind::Sphere as usize].len(), 1);
        assert!(lists.lists[MeshKind::Sphere as usize][0].world_from_mesh[0][0] == 2.0);
    }

    #[test]
    fn geoms_out_of_view_are_culled_and_those_overlapping_the_edge_kept() {
        let view = overhead_view();
        let mut lists = InstanceLists::default();
        // The view spans |x| <= 10 m at depth 10 m (z = 0).
        lists.push_geom(&sphere_at([0.0, 0.0, 11.0], 0.5), &view); // behind
        lists.push_geom(&sphere_at([0.0, 0.0, -95.0], 1.0), &view); // beyond zfar
        lists.push_geom(&sphere_at([12.0, 0.0, 0.0], 1.0), &view); // right of view
        lists.push_geom(&sphere_at([0.0, -12.0, 0.0], 1.0), &view); // below view
        assert_eq!(lists.len(), 0);
        // Centre outside the edge, but the sphere reaches in.
        lists.push_geom(&sphere_at([10.5, 0.0, 0.0], 1.0), &view);
        lists.push_geom(&sphere_at([0.0, 0.0, 10.05], 0.5), &view); // around znear
        assert_eq!(lists.len(), 2);
    }

    #[test]
    fn capsule_is_a_cylinder_and_two_caps_along_its_axis() {
        let mut lists = InstanceLists::default();
        // Rotated 90 degrees about x: the local z axis points along world -y.
        let mat = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0];
        lists.push_geom(
            &Geom {
                shape: Shape::Capsule,
                size: [0.1, 0.3, 0.0],
                pos: [1.0, 2.0, 3.0],
                mat,
                rgba: [1.0, 0.0, 0.0, 1.0],
            },
            &overhead_view(),
        );
        assert_eq!(of(&lists, MeshKind::Cylinder).len(), 1);
        let caps = &of(&lists, MeshKind::Hemisphere);
        assert_eq!(caps.len(), 2);
        let centres: Vec<[f32; 3]> = caps
            .iter()
            .map(|c| [0, 1, 2].map(|row| c.world_from_mesh[row][3]))
            .collect();
        let expected = [[1.0, 1.7, 3.0], [1.0, 2.3, 3.0]];
        for (centre, expected) in centres.iter().zip(expected) {
            for k in 0..3 {
                assert!((centre[k] - expected[k]).abs() < 1e-6, "{centres:?}");
            }
        }
        assert!((caps[0].world_from_mesh[0][0] - 0.1).abs() < 1e-7);
        // Each cap's local +z (its pole) points away from the capsule centre.
        let pole = |cap: &Instance| [0, 1, 2].map(|row| cap.world_from_mesh[row][2]);
        assert!(pole(&caps[0])[1] < -0.09 && pole(&caps[1])[1] > 0.09);
    }

    #[test]
    fn zero_sized_plane_is_large_and_invisible_geoms_are_skipped() {
        let mut lists = InstanceLists::default();
        let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        lists.push_geom(
            &Geom {
                shape: Shape::Plane,
                size: [0.0, 2.0, 0.1],
                pos: [0.0; 3],
                mat: identity,
                rgba: [0.5, 0.5, 0.5, 1.0],
            },
            &overhead_view(),
        );
        let plane = lists.lists[MeshKind::Quad as usize][0];
        assert_eq!(plane.world_from_mesh[0][0], LARGE_PLANE_HALF_EXTENT);
        assert_eq!(plane.world_from_mesh[1][1], 2.0);
        lists.push_geom(
            &Geom {
                shape: Shape::Box,
                size: [1.0; 3],
                pos: [0.0; 3],
                mat: identity,
                rgba: [0.5, 0.5, 0.5, 0.0],
            },
            &overhead_view(),
        );
        lists.push_geom(
            &Geom {
                shape: Shape::Box,
                size: [1.0; 3],
                pos: [f32::NAN, 0.0, 0.0],
                mat: identity,
                rgba: [0.5, 0.5, 0.5, 1.0],
            },
            &overhead_view(),
        );
        assert_eq!(lists.len(), 1);
    }
}
