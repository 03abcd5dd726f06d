//! A synthetic scene shaped like the Jaco stacking view, and a frame-time
//! benchmark over it.

use std::time::Instant;

use crate::{Camera, FrameStats, Geom, RenderError, Renderer, Scene, Shape};

const IDENTITY: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// Rotation about z by `angle` then about the new y by `tilt`, row major.
fn rotation(angle: f32, tilt: f32) -> [f32; 9] {
    let (sa, ca) = angle.sin_cos();
    let (st, ct) = tilt.sin_cos();
    // Rz(angle) * Ry(tilt)
    [ca * ct, -sa, ca * st, sa * ct, ca, sa * st, -st, 0.0, ct]
}

/// About 60 geoms: a floor, a table, two blocks and an arm of capsules,
/// cylinders, spheres and boxes. `phase` moves the arm and the blocks, so
/// successive frames differ.
pub fn synthetic_scene(phase: f32) -> Scene {
    let mut geoms = vec![
        Geom {
            shape: Shape::Plane,
            size: [0.0, 0.0, 0.1],
            pos: [0.0, 0.0, 0.0],
            mat: IDENTITY,
            rgba: [0.35, 0.35, 0.38, 1.0],
        },
        Geom {
            shape: Shape::Box,
            size: [0.4, 0.4, 0.02],
            pos: [0.0, 0.0, 0.38],
            mat: IDENTITY,
            rgba: [0.55, 0.42, 0.3, 1.0],
        },
    ];
    for (x, y) in [
        (-0.35f32, -0.35f32),
        (0.35, -0.35),
        (-0.35, 0.35),
        (0.35, 0.35),
    ] {
        geoms.push(Geom {
            shape: Shape::Cylinder,
            size: [0.02, 0.18, 0.0],
            pos: [x, y, 0.18],
            mat: IDENTITY,
            rgba: [0.3, 0.3, 0.3, 1.0],
        });
    }
    // Pink block, and the orange one sliding with the phase.
    geoms.push(Geom {
        shape: Shape::Box,
        size: [0.025, 0.025, 0.025],
        pos: [0.1, 0.05, 0.425],
        mat: rotation(0.3, 0.0),
        rgba: [0.9, 0.45, 0.65, 1.0],
    });
    geoms.push(Geom {
        shape: Shape::Box,
        size: [0.025, 0.025, 0.025],
        pos: [-0.1 + 0.05 * phase.sin(), 0.0, 0.425],
        mat: rotation(-0.2 + phase, 0.0),
        rgba: [1.0, 0.55, 0.1, 1.0],
    });
    // The arm: a chain of links, each a capsule with a joint cylinder and a
    // few small details, bending with the phase.
    let mut base = [-0.05f32, -0.3, 0.4];
    let mut heading = 0.0f32;
    for link in 0..9 {
        let bend = 0.25 * link as f32 + 0.2 * (phase + link as f32).sin();
        heading += 0.2 * (phase * 0.5).cos();
        let mat = rotation(heading, bend);
        let axis = [mat[2], mat[5], mat[8]];
        let half_length = 0.05;
        let centre = [0, 1, 2].map(|k| base[k] + axis[k] * half_length);
        geoms.push(Geom {
            shape: Shape::Capsule,
            size: [0.03, half_length, 0.0],
            pos: centre,
            mat,
            rgba: [0.15, 0.15, 0.18, 1.0],
        });
        geoms.push(Geom {
            shape: Shape::Cylinder,
            size: [0.035, 0.02, 0.0],
            pos: base,
            mat: rotation(heading + 1.57, 1.57),
            rgba: [0.6, 0.6, 0.65, 1.0],
        });
        geoms.push(Geom {
            shape: Shape::Sphere,
            size: [0.015, 0.0, 0.0],
            pos: centre.map(|c| c + 0.02),
            mat: IDENTITY,
            rgba: [0.8, 0.8, 0.85, 1.0],
        });
        geoms.push(Geom {
            shape: Shape::Box,
            size: [0.01, 0.02, 0.03],
            pos: centre.map(|c| c - 0.02),
            mat,
            rgba: [0.25, 0.25, 0.3, 1.0],
        });
        geoms.push(Geom {
            shape: Shape::Ellipsoid,
            size: [0.02, 0.01, 0.015],
            pos: [centre[0], centre[1] + 0.03, centre[2]],
            mat,
            rgba: [0.5, 0.5, 0.55, 1.0],
        });
        base = [0, 1, 2].map(|k| base[k] + axis[k] * 2.0 * half_length);
    }
    // Three fingers.
    for finger in 0..3 {
        let angle = finger as f32 * 2.1;
        geoms.push(Geom {
            shape: Shape::Capsule,
            size: [0.008, 0.025, 0.0],
            pos: [
                base[0] + 0.02 * angle.cos(),
                base[1] + 0.02 * angle.sin(),
                base[2] - 0.02,
            ],
            mat: rotation(angle, 0.3),
            rgba: [0.2, 0.2, 0.2, 1.0],
        });
    }
    Scene {
        geoms,
        camera: Some(Camera {
            pos: [0.0, 0.75, 1.05],
            forward: [0.0, -0.75, -0.6],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 45.0,
            znear: 0.02,
            zfar: 10.0,
        }),
    }
}

/// Figures of one [`run`].
#[derive(Debug, Clone, PartialEq)]
pub struct BenchFigures {
    /// Mean milliseconds per 128x128 frame, readback to the CPU included.
    pub render_ms_128: f64,
    /// CPU milliseconds (all threads of the process, the software
    /// rasteriser's included) per 128x128 frame; NaN where not measurable.
    /// Less sensitive than the wall time to other load on the machine.
    pub cpu_ms_128: f64,
    /// Mean milliseconds per 64x64 frame, readback included.
    pub render_ms_64: f64,
    /// Mean milliseconds per 128x128 frame with no geoms: the fixed cost of
    /// a submission and its readback.
    pub empty_ms_128: f64,
    /// Geoms in the synthetic scene.
    pub geoms: usize,
    /// Triangles drawn in the last 128x128 frame.
    pub triangles_128: u32,
    /// Frames timed at each size.
    pub frames: u32,
    /// [`Renderer::adapter_info`].
    pub adapter: String,
}

impl BenchFigures {
    /// One line of JSON.
    pub fn to_json(&self) -> String {
        let adapter: String = self
            .adapter
            .chars()
            .flat_map(|c| match c {
                '"' => vec!['\\', '"'],
                '\\' => vec!['\\', '\\'],
                c if c.is_control() => vec![' '],
                c => vec![c],
            })
            .collect();
        // JSON has no NaN.
        let cpu = if self.cpu_ms_128.is_finite() {
            format!("{:.4}", self.cpu_ms_128)
        } else {
            "null".into()
        };
        format!(
            "{{\"render_ms_128\":{:.4},\"cpu_ms_128\":{},\"render_ms_64\":{:.4},\"empty_ms_128\":{:.4},\"geoms\":{},\"triangles_128\":{},\"frames\":{},\"adapter\":\"{}\"}}",
            self.render_ms_128,
            cpu,
            self.render_ms_64,
            self.empty_ms_128,
            self.geoms,
            self.triangles_128,
            self.frames,
            adapter
        )
    }
}

/// CPU seconds this process has used, all threads (driver threads
/// included), from `/proc/self/stat`; `None` where that is not readable.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields of the line, in clock ticks (100 per second on
    // Linux).
    let after_name = &stat[stat.rfind(')')? + 2..];
    let mut fields = after_name.split_whitespace().skip(11);
    let user: f64 = fields.next()?.parse().ok()?;
    let system: f64 = fields.next()?.parse().ok()?;
    Some((user + system) / 100.0)
}

/// (wall ms per frame, CPU ms per frame, adapter, last frame's stats).
fn time_frames(
    size: u32,
    frames: u32,
    empty: bool,
) -> Result<(f64, Option<f64>, String, FrameStats), RenderError> {
    let mut renderer = Renderer::new(size, size)?;
    let mut out = vec![0u8; size as usize * size as usize * 3];
    let mut scenes: Vec<Scene> = (0..16).map(|i| synthetic_scene(i as f32 * 0.1)).collect();
    if empty {
        scenes.iter_mut().for_each(|scene| scene.geoms.clear());
    }
    // Warm up: pipelines, first allocations.
    for scene in &scenes {
        renderer.render(scene, &mut out)?;
    }
    let cpu_start = process_cpu_seconds();
    let start = Instant::now();
    for frame in 0..frames {
        renderer.render(&scenes[frame as usize % scenes.len()], &mut out)?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let per_frame = |s: f64| 1e3 * s / f64::from(frames.max(1));
    let cpu = cpu_start
        .zip(process_cpu_seconds())
        .map(|(start, end)| per_frame(end - start));
    Ok((
        per_frame(seconds),
        cpu,
        renderer.adapter_info(),
        renderer.last_frame_stats(),
    ))
}

/// Renders the synthetic scene `frames` times at 128x128 and at 64x64 and
/// reports the mean time per frame.
pub fn run(frames: u32) -> Result<BenchFigures, RenderError> {
    let (render_ms_128, cpu_ms_128, adapter, stats) = time_frames(128, frames, false)?;
    let (render_ms_64, _, _, _) = time_frames(64, frames, false)?;
    let (empty_ms_128, _, _, _) = time_frames(128, frames, true)?;
    Ok(BenchFigures {
        render_ms_128,
        cpu_ms_128: cpu_ms_128.unwrap_or(f64::NAN),
        render_ms_64,
        empty_ms_128,
        geoms: synthetic_scene(0.0).geoms.len(),
        triangles_128: stats.triangles,
        frames,
        adapter,
    })
}
