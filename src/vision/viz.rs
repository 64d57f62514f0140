//! Side-by-side match pictures: lines coloured by confidence, or green/red by correctness.

use std::io::Cursor;
use std::path::Path;

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_line_segment_mut};

use super::load::to_u8;
use crate::error::{Error, Result};
use crate::image::Image;
use crate::output::write_atomic;

/// How to colour each match line.
pub enum Colouring<'a> {
    /// By score, red (low) through yellow to green (high).
    Confidence(&'a [f32]),
    /// Green where correct, red where not.
    Correctness(&'a [bool]),
}

/// Draws both images side by side, their keypoints, and a line per match (i, j).
pub fn render(
    images: [&Image; 2],
    keypoints: [&[[f32; 2]]; 2],
    matches: &[(usize, usize)],
    colouring: Colouring,
) -> RgbImage {
    let (w0, h) = (images[0].width, images[0].height.max(images[1].height));
    let mut canvas = RgbImage::new((w0 + images[1].width) as u32, h as u32);
    for (image, offset) in [(images[0], 0), (images[1], w0)] {
        let gray = to_u8(image);
        for (x, y, p) in gray.enumerate_pixels() {
            let v = p[0];
            canvas.put_pixel(x + offset as u32, y, Rgb([v, v, v]));
        }
    }
    let offsets = [0.0, w0 as f32];
    for (side, points) in keypoints.iter().enumerate() {
        for p in points.iter() {
            let centre = ((p[0] + offsets[side]).round() as i32, p[1].round() as i32);
            draw_filled_circle_mut(&mut canvas, centre, 1, Rgb([0, 160, 255]));
        }
    }
    for (k, &(i, j)) in matches.iter().enumerate() {
        let colour = match &colouring {
            Colouring::Confidence(scores) => confidence_colour(scores[k]),
            Colouring::Correctness(correct) if correct[k] => Rgb([0, 220, 0]),
            Colouring::Correctness(_) => Rgb([230, 0, 0]),
        };
        let (p, q) = (keypoints[0][i], keypoints[1][j]);
        draw_line_segment_mut(&mut canvas, (p[0], p[1]), (q[0] + offsets[1], q[1]), colour);
    }
    canvas
}

fn confidence_colour(score: f32) -> Rgb<u8> {
    let s = score.clamp(0.0, 1.0);
    let red = (255.0 * (2.0 - 2.0 * s).min(1.0)) as u8;
    let green = (255.0 * (2.0 * s).min(1.0)) as u8;
    Rgb([red, green, 0])
}

/// Writes a PNG (any 8-bit gray or RGB buffer) atomically.
pub fn save_png<P>(image: &image::ImageBuffer<P, Vec<u8>>, path: &Path) -> Result<()>
where
    P: image::PixelWithColorType<Subpixel = u8>,
{
    check_png_path(path)?;
    let mut bytes = Cursor::new(Vec::new());
    image
        .write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|e| Error::output(path.display(), "cannot encode PNG").caused_by(e))?;
    write_atomic(path, bytes.get_ref())
}

/// Drawings are PNG: a path with another extension is refused rather than given PNG bytes.
pub fn check_png_path(path: &Path) -> Result<()> {
    match crate::output::extension(path).as_deref() {
        Some("png") => Ok(()),
        _ => Err(Error::output(path.display(), "the drawing is a PNG: name it .png")),
    }
}
