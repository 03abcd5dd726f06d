//! Frame time of the renderer on a synthetic ~60-geom scene.
//!
//! `render_bench [FRAMES]` (default 2000) prints one JSON line:
//! `{"render_ms_128":..,"cpu_ms_128":..,"render_ms_64":..,"empty_ms_128":..,
//! "geoms":..,"triangles_128":..,"frames":..,"adapter":"..",
//! "heap_allocations_per_frame":..}`. The last
//! figure counts every heap allocation in the process during steady-state
//! frames (this crate's own code makes none; wgpu's command encoding and
//! mapping make some).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

struct CountingAllocator;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator unchanged, only counting calls.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller's contract for `alloc` is passed on as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations_per_frame() -> Result<f64, render::RenderError> {
    let mut renderer = render::Renderer::new(128, 128)?;
    let scene = render::bench::synthetic_scene(0.3);
    let mut out = vec![0u8; 128 * 128 * 3];
    for _ in 0..50 {
        renderer.render(&scene, &mut out)?;
    }
    let frames = 200;
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for _ in 0..frames {
        renderer.render(&scene, &mut out)?;
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    Ok((after - before) as f64 / f64::from(frames))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames = match std::env::args().nth(1) {
        Some(text) => text.parse()?,
        None => 2000,
    };
    let figures = render::bench::run(frames)?;
    let allocations = allocations_per_frame()?;
    let json = figures.to_json();
    let json = json.trim_end_matches('}');
    println!("{json},\"heap_allocations_per_frame\":{allocations:.1}}}");
    Ok(())
}
