//! Unit meshes, one per drawn primitive, in the geom's local frame.
//!
//! Every mesh is closed (except the plane quad, which faces +z, as MuJoCo's
//! planes do) and wound counter-clockwise seen from outside, so back faces
//! can be culled.

use std::f32::consts::PI;

/// Tessellation of the round meshes: longitudes of the sphere and sides of
/// the cylinder, and latitude bands of the sphere (even, so a hemisphere is
/// half of it). Every triangle costs time on a software rasteriser, so
/// small (far or thin) geoms use the coarse level; see
/// [`crate::geometry::COARSE_BELOW_PIXELS`].
#[derive(Debug, Clone, Copy)]
struct Tessellation {
    segments: u16,
    rings: u16,
}

/// Edges stray at most r (1 - cos(pi / 8)) = 0.08 r from the true circle:
/// under half a pixel for a radius under 6 pixels.
const COARSE: Tessellation = Tessellation {
    segments: 8,
    rings: 6,
};
/// 0.02 r: under half a pixel up to a radius of 25 pixels.
const FINE: Tessellation = Tessellation {
    segments: 16,
    rings: 10,
};

/// One mesh vertex: position and outward unit normal, both local.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Vertex {
    pub(crate) position: [f32; 3],
    pub(crate) normal: [f32; 3],
}

/// The unit meshes every shape is drawn with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum MeshKind {
    /// Unit sphere (radius 1).
    Sphere = 0,
    /// [`MeshKind::Sphere`] with fewer triangles.
    CoarseSphere = 1,
    /// The z >= 0 half of the unit sphere, open at the equator (a capsule's
    /// cap; the cylinder closes it).
    Hemisphere = 2,
    /// [`MeshKind::Hemisphere`] with fewer triangles.
    CoarseHemisphere = 3,
    /// Radius 1, z from -1 to 1, with caps.
    Cylinder = 4,
    /// [`MeshKind::Cylinder`] with fewer triangles.
    CoarseCylinder = 5,
    /// The cube [-1, 1]^3.
    Cube = 6,
    /// The square [-1, 1]^2 at z = 0, facing +z.
    Quad = 7,
}

impl MeshKind {
    /// The coarse version of a round mesh; other meshes are unchanged.
    pub(crate) fn coarse(self) -> MeshKind {
        match self {
            MeshKind::Sphere => MeshKind::CoarseSphere,
            MeshKind::Hemisphere => MeshKind::CoarseHemisphere,
            MeshKind::Cylinder => MeshKind::CoarseCylinder,
            other => other,
        }
    }
}

/// How many mesh kinds there are. Drawn in this order: the large, flat ones
/// last, so the depth test spares them the pixels already covered.
pub(crate) const MESH_KINDS: usize = 8;

/// Where one mesh lies in the shared vertex and index buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct MeshRange {
    pub(crate) base_vertex: i32,
    pub(crate) first_index: u32,
    pub(crate) index_count: u32,
}

/// All unit meshes packed into one vertex and one index list.
pub(crate) struct MeshSet {
    pub(crate) vertices: Vec<Vertex>,
    pub(crate) indices: Vec<u16>,
    pub(crate) ranges: [MeshRange; MESH_KINDS],
}

impl MeshSet {
    pub(crate) fn build() -> MeshSet {
        let mut set = MeshSet {
            vertices: Vec::new(),
            indices: Vec::new(),
            ranges: [MeshRange {
                base_vertex: 0,
                first_index: 0,
                index_count: 0,
            }; MESH_KINDS],
        };
        set.append(MeshKind::Sphere, sphere(FINE, FINE.rings));
        set.append(MeshKind::CoarseSphere, sphere(COARSE, COARSE.rings));
        set.append(MeshKind::Hemisphere, sphere(FINE, FINE.rings / 2));
        set.append(MeshKind::CoarseHemisphere, sphere(COARSE, COARSE.rings / 2));
        set.append(MeshKind::Cylinder, cylinder(FINE));
        set.append(MeshKind::CoarseCylinder, cylinder(COARSE));
        set.append(MeshKind::Cube, cube());
        set.append(MeshKind::Quad, quad());
        set
    }

    fn append(&mut self, kind: MeshKind, (vertices, indices): (Vec<Vertex>, Vec<u16>)) {
        self.ranges[kind as usize] = MeshRange {
            base_vertex: self.vertices.len() as i32,
            first_index: self.indices.len() as u32,
            index_count: indices.len() as u32,
        };
        self.vertices.extend_from_slice(&vertices);
        self.indices.extend_from_slice(&indices);
    }
}

fn vertex(position: [f32; 3], normal: [f32; 3]) -> Vertex {
    Vertex { position, normal }
}

/// The unit sphere from the +z pole down through `bands` of the
/// tessellation's latitude bands (all of them for a whole sphere, half for
/// the upper hemisphere).
fn sphere(tessellation: Tessellation, bands: u16) -> (Vec<Vertex>, Vec<u16>) {
    let Tessellation { segments, rings } = tessellation;
    let mut vertices = Vec::new();
    let mut indices = Vec::new();
    for ring in 0..=bands {
        let polar = PI * f32::from(ring) / f32::from(rings);
        for segment in 0..=segments {
            let azimuth = 2.0 * PI * f32::from(segment) / f32::from(segments);
            let p = [
                polar.sin() * azimuth.cos(),
                polar.sin() * azimuth.sin(),
                polar.cos(),
            ];
            vertices.push(vertex(p, p));
        }
    }
    let row = segments + 1;
    for ring in 0..bands {
        for segment in 0..segments {
            let a = ring * row + segment;
            let b = a + row;
            let c = b + 1;
            let d = a + 1;
            // The first band has a degenerate triangle at the pole, the last
            // one too: leave them out.
            if ring != 0 {
                indices.extend_from_slice(&[a, b, d]);
            }
            if ring != rings - 1 {
                indices.extend_from_slice(&[d, b, c]);
            }
        }
    }
    (vertices, indices)
}

fn cylinder(tessellation: Tessellation) -> (Vec<Vertex>, Vec<u16>) {
    let Tessellation { segments, .. } = tessellation;
    let mut vertices = Vec::new();
    let mut indices = Vec::new();
    let angle = |segment: u16| 2.0 * PI * f32::from(segment) / f32::from(segments);
    // Side: pairs (bottom, top) per segment boundary.
    for segment in 0..=segments {
        let (s, c) = angle(segment).sin_cos();
        vertices.push(vertex([c, s, -1.0], [c, s, 0.0]));
        vertices.push(vertex([c, s, 1.0], [c, s, 0.0]));
    }
    for segment in 0..segments {
        let bottom = 2 * segment;
        let top = bottom + 1;
        let next_bottom = bottom + 2;
        let next_top = bottom + 3;
        indices.extend_from_slice(&[bottom, next_bottom, next_top, bottom, next_top, top]);
    }
    // Caps: a centre and a ring each.
    for (z, normal) in [(1.0f32, [0.0, 0.0, 1.0]), (-1.0, [0.0, 0.0, -1.0])] {
        let centre = vertices.len() as u16;
        vertices.push(vertex([0.0, 0.0, z], normal));
        for segment in 0..segments {
            let (s, c) = angle(segment).sin_cos();
            vertices.push(vertex([c, s, z], normal));
        }
        for segment in 0..segments {
            let here = centre + 1 + segment;
            let next = centre + 1 + (segment + 1) % segments;
            if z > 0.0 {
                indices.extend_from_slice(&[centre, here, next]);
            } else {
                indices.extend_from_slice(&[centre, next, here]);
            }
        }
    }
    (vertices, indices)
}

fn cube() -> (Vec<Vertex>, Vec<u16>) {
    // (normal, u, v) with u x v = normal.
    let faces: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
        ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
        ([-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]),
        ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
        ([0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        ([0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
    ];
    let mut vertices = Vec::new();
    let mut indices = Vec::new();
    for (normal, u, v) in faces {
        let first = vertices.len() as u16;
        for (su, sv) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p = [0, 1, 2].map(|k| normal[k] + su * u[k] + sv * v[k]);
            vertices.push(vertex(p, normal));
        }
        indices.extend_from_slice(&[first, first + 1, first + 2, first, first + 2, first + 3]);
    }
    (vertices, indices)
}

fn quad() -> (Vec<Vertex>, Vec<u16>) {
    let normal = [0.0, 0.0, 1.0];
    let vertices = vec![
        vertex([-1.0, -1.0, 0.0], normal),
        vertex([1.0, -1.0, 0.0], normal),
        vertex([1.0, 1.0, 0.0], normal),
        vertex([-1.0, 1.0, 0.0], normal),
    ];
    (vertices, vec![0, 1, 2, 0, 2, 3])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }

    fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    }

    fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }

    /// Every triangle's geometric normal (from its winding) points along the
    /// vertex normals, i.e. outwards: back-face culling then keeps the
    /// outside.
    #[test]
    fn triangles_are_wound_counter_clockwise_seen_from_outside() {
        let set = MeshSet::build();
        for (kind, range) in set.ranges.iter().enumerate() {
            assert!(range.index_count > 0 && range.index_count % 3 == 0);
            let first = range.first_index as usize;
            let indices = &set.indices[first..first + range.index_count as usize];
            for triangle in indices.chunks(3) {
                let v: [Vertex; 3] = std::array::from_fn(|k| {
                    set.vertices[range.base_vertex as usize + triangle[k] as usize]
                });
                let geometric = cross(
                    sub(v[1].position, v[0].position),
                    sub(v[2].position, v[0].position),
                );
                let area2 = dot(geometric, geometric).sqrt();
                assert!(area2 > 1e-6, "degenerate triangle in mesh {kind}");
                let mean_normal =
                    [0, 1, 2].map(|k| v[0].normal[k] + v[1].normal[k] + v[2].normal[k]);
                assert!(
                    dot(geometric, mean_normal) > 0.0,
                    "mesh {kind}: triangle {triangle:?} faces inwards"
                );
            }
        }
    }

    #[test]
    fn unit_meshes_span_minus_one_to_one() {
        let set = MeshSet::build();
        for vertex in &set.vertices {
            for coordinate in vertex.position {
                assert!((-1.0 - 1e-6..=1.0 + 1e-6).contains(&coordinate));
            }
            let n = vertex.normal;
            assert!((dot(n, n) - 1.0).abs() < 1e-5);
        }
    }
}
