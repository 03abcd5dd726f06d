//! Frame time of the renderer on a synthetic ~60-geom scene.
//!
//! `bench [FRAMES]` (default 2000) prints one JSON line:
//! `{"render_ms_128":..,"render_ms_64":..,"geoms":..,"frames":..,"adapter":".."}`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames = match std::env::args().nth(1) {
        Some(text) => text.parse()?,
        None => 2000,
    };
    let figures = render::bench::run(frames)?;
    println!("{}", figures.to_json());
    Ok(())
}
