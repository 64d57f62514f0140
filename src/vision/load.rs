//! Image loading (every format the `image` crate reads) to grayscale in [0, 1], and resizing
//! to a longest side with the coordinate maps between the two pixel grids.

use std::path::Path;

use image::imageops::FilterType;
use image::{ImageBuffer, Luma};

use crate::error::{Error, Result};
use crate::image::GrayImage;

/// Loads an image file as grayscale f32 in [0, 1].
pub fn load_gray(path: &Path) -> Result<GrayImage> {
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let reader = reader.with_guessed_format().map_err(|e| Error::io(path, e))?;
    let decoded =
        reader.decode().map_err(|e| Error::Input(format!("{}: cannot decode image ({e})", path.display())))?;
    let luma = decoded.to_luma32f();
    let (w, h) = luma.dimensions();
    GrayImage::new(w as usize, h as usize, luma.into_raw())
}

/// An image resized so that its longest side is `long_side`, with the scale factors per axis
/// (resized / original), or the image itself when it already fits.
pub struct Resized {
    pub image: GrayImage,
    pub scale: (f32, f32),
}

/// Resizes to a longest side (bilinear, as the paper's evaluation); `None` keeps the size.
pub fn resize_longest(image: &GrayImage, long_side: Option<usize>) -> Result<Resized> {
    let Some(long_side) = long_side.filter(|&l| l != image.width.max(image.height)) else {
        return Ok(Resized { image: image.clone(), scale: (1.0, 1.0) });
    };
    if long_side == 0 {
        return Err(Error::Input("--resize must be positive".into()));
    }
    let factor = long_side as f64 / image.width.max(image.height) as f64;
    let w = ((image.width as f64 * factor).round() as usize).max(1);
    let h = ((image.height as f64 * factor).round() as usize).max(1);
    let buffer: ImageBuffer<Luma<f32>, Vec<f32>> =
        ImageBuffer::from_raw(image.width as u32, image.height as u32, image.data.clone())
            .expect("GrayImage holds width·height values");
    let resized = image::imageops::resize(&buffer, w as u32, h as u32, FilterType::Triangle);
    Ok(Resized {
        image: GrayImage::new(w, h, resized.into_raw())?,
        scale: (w as f32 / image.width as f32, h as f32 / image.height as f32),
    })
}

impl Resized {
    /// Original pixels → resized pixels; (0, 0) is the centre of the top-left pixel in both.
    pub fn to_resized(&self, p: [f32; 2]) -> [f32; 2] {
        [(p[0] + 0.5) * self.scale.0 - 0.5, (p[1] + 0.5) * self.scale.1 - 0.5]
    }

    /// Resized pixels → original pixels.
    pub fn to_original(&self, p: [f32; 2]) -> [f32; 2] {
        [(p[0] + 0.5) / self.scale.0 - 0.5, (p[1] + 0.5) / self.scale.1 - 0.5]
    }
}

/// The image as 8-bit luma, for detectors and drawing.
pub fn to_u8(image: &GrayImage) -> image::GrayImage {
    let data = image.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::GrayImage::from_raw(image.width as u32, image.height as u32, data).expect("sized")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinate_maps_are_inverse_and_centre_aligned() {
        let image = GrayImage::new(40, 20, vec![0.5; 800]).unwrap();
        let r = resize_longest(&image, Some(20)).unwrap();
        assert_eq!((r.image.width, r.image.height), (20, 10));
        // The outer edge of the image maps to the outer edge: −0.5 stays −0.5.
        assert_eq!(r.to_resized([-0.5, -0.5]), [-0.5, -0.5]);
        assert_eq!(r.to_resized([39.5, 19.5]), [19.5, 9.5]);
        let p = [13.25, 7.5];
        let back = r.to_original(r.to_resized(p));
        assert!((back[0] - p[0]).abs() < 1e-5 && (back[1] - p[1]).abs() < 1e-5);
    }
}
