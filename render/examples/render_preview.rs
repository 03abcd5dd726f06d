//! Writes the synthetic bench scene as a PNG: `render_preview OUT.png [SIZE]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: render_preview OUT.png [SIZE]")?;
    let size: u32 = match args.next() {
        Some(text) => text.parse()?,
        None => 128,
    };
    let mut renderer = render::Renderer::new(size, size)?;
    let mut frame = vec![0u8; size as usize * size as usize * 3];
    renderer.render(&render::bench::synthetic_scene(0.0), &mut frame)?;
    let file = std::io::BufWriter::new(std::fs::File::create(&path)?);
    let mut encoder = png::Encoder::new(file, size, size);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header()?.write_image_data(&frame)?;
    eprintln!("{path}: {}", renderer.adapter_info());
    Ok(())
}
