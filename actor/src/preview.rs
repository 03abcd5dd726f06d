//! `actor render`: the agent's view of the first frame of an episode, as PNG.

use crate::{ActorError, TaskArg, image_size_arg};
use clap::Args;
use serde::Serialize;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Arguments of `actor render`.
#[derive(Debug, Clone, Args)]
pub struct RenderArgs {
    /// Scene to render.
    #[arg(long, value_enum)]
    pub task: TaskArg,
    /// Episode seed (block positions for stack, initial pose for walker).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output PNG file.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame side in pixels (default: 128 for stack, 64 for walker).
    #[arg(long, value_parser = image_size_arg)]
    pub image_size: Option<u32>,
}

/// The JSON line `render` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RenderSummary {
    pub out: PathBuf,
    pub task: &'static str,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
}

/// Renders the first frame after `reset(seed)` and writes it as PNG.
pub fn run(args: &RenderArgs) -> Result<RenderSummary, ActorError> {
    let size = args
        .image_size
        .unwrap_or_else(|| args.task.default_image_size());
    let mut env = sim::make_env(args.task.task(), size)?;
    env.reset(args.seed);
    let mut frame = vec![0u8; (size as usize).pow(2) * 3];
    env.render(&mut frame)?;
    write_png(&args.out, size, size, &frame)?;
    let summary = RenderSummary {
        out: args.out.clone(),
        task: args.task.name(),
        seed: args.seed,
        width: size,
        height: size,
    };
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summary serialises")
    );
    Ok(summary)
}

/// Writes an RGB u8 image (row 0 at the top) as an 8-bit RGB PNG.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), ActorError> {
    let file = File::create(path).map_err(|source| ActorError::Create {
        path: path.to_path_buf(),
        source,
    })?;
    let png_error = |source| ActorError::Png {
        path: path.to_path_buf(),
        source,
    };
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(png_error)?;
    writer.write_image_data(rgb).map_err(png_error)?;
    writer.finish().map_err(png_error)
}
