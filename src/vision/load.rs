//! Image loading (every format the `image` crate reads) to gray or RGB in [0, 1], and
//! resizing to a longest side with the coordinate maps between the two pixel grids.

use std::path::Path;

use image::imageops::FilterType;
use image::{ImageBuffer, ImageDecoder, Luma};

use crate::error::{Error, Result};
use crate::image::Image;

/// Loads an image file as f32 in [0, 1]: gray for `channels` = 1; for 3, RGB as stored (a
/// grayscale file is replicated, as an RGB backbone wants).
pub fn load_image(path: &Path, channels: usize) -> Result<Image> {
    load_image_checked(path, channels, |_, _| Ok(()))
}

/// The same, with `check` shown the image's size (W, H) and the bytes decoding it takes (the
/// decoder's buffer and the f32 copies made from it) as its header gives them, before a pixel
/// is decoded: a small file may hold a huge image.
pub fn load_image_checked(
    path: &Path,
    channels: usize,
    check: impl FnOnce((usize, usize), u64) -> Result<()>,
) -> Result<Image> {
    refuse_truncated_jpeg(path)?;
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let reader = reader.with_guessed_format().map_err(|e| Error::io(path, e))?;
    let undecodable = |e| Error::image(path.display(), "cannot decode image").caused_by(e);
    let decoder = reader.into_decoder().map_err(undecodable)?;
    let (w, h) = decoder.dimensions();
    // RGB is converted twice: to interleaved f32, then to planes.
    let copies = 4 * channels as u64 * if channels == 1 { 1 } else { 2 };
    check((w as usize, h as usize), decoder.total_bytes().saturating_add(copies * w as u64 * h as u64))?;
    let decoded = image::DynamicImage::from_decoder(decoder).map_err(undecodable)?;
    let (w, h) = (decoded.width() as usize, decoded.height() as usize);
    if channels == 1 {
        return Image::new(w, h, decoded.to_luma32f().into_raw());
    }
    let rgb = decoded.to_rgb32f().into_raw();
    let planes = (0..3).flat_map(|c| rgb.iter().skip(c).step_by(3).copied()).collect();
    Image::with_channels(w, h, 3, planes)
}

/// A JPEG cut short still decodes (to a partly grey image) in the `image` crate: refuse one
/// whose end-of-image marker is missing from its last bytes.
fn refuse_truncated_jpeg(path: &Path) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = [0u8; 2];
    if file.read_exact(&mut head).is_err() || head != [0xFF, 0xD8] {
        return Ok(()); // not a JPEG: its decoder judges it
    }
    let len = file.seek(SeekFrom::End(0)).map_err(|e| Error::io(path, e))?;
    let tail_len = len.min(256);
    let mut tail = vec![0u8; tail_len as usize];
    file.seek(SeekFrom::Start(len - tail_len))
        .and_then(|_| file.read_exact(&mut tail))
        .map_err(|e| Error::io(path, e))?;
    if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err(Error::image(path.display(), "a truncated JPEG (no end-of-image marker): the file is cut short"));
    }
    Ok(())
}

/// Loads an image file as grayscale f32 in [0, 1].
pub fn load_gray(path: &Path) -> Result<Image> {
    load_image(path, 1)
}

/// An image resized so that its longest side is `long_side`, with the scale factors per axis
/// (resized / original), or the image itself when it already fits.
pub struct Resized {
    pub image: Image,
    pub scale: (f32, f32),
}

/// The size `resize_longest` gives a width×height image.
pub fn resized_size(width: usize, height: usize, long_side: Option<usize>) -> Result<(usize, usize)> {
    let Some(long_side) = long_side else { return Ok((width, height)) };
    if long_side == 0 {
        return Err(Error::Argument("resize: the longest side must be positive".into()));
    }
    let factor = long_side as f64 / width.max(height) as f64;
    Ok((((width as f64 * factor).round() as usize).max(1), ((height as f64 * factor).round() as usize).max(1)))
}

/// Resizes to a longest side (bilinear, as the paper's evaluation); `None` keeps the size.
pub fn resize_longest(image: &Image, long_side: Option<usize>) -> Result<Resized> {
    let Some(long_side) = long_side.filter(|&l| l != image.width.max(image.height)) else {
        return Ok(Resized { image: image.clone(), scale: (1.0, 1.0) });
    };
    let (w, h) = resized_size(image.width, image.height, Some(long_side))?;
    let plane = image.width * image.height;
    let mut data = Vec::with_capacity(w * h * image.channels);
    for channel in image.data.chunks_exact(plane) {
        let buffer: ImageBuffer<Luma<f32>, Vec<f32>> =
            ImageBuffer::from_raw(image.width as u32, image.height as u32, channel.to_vec())
                .expect("an image plane holds width·height values");
        data.extend(image::imageops::resize(&buffer, w as u32, h as u32, FilterType::Triangle).into_raw());
    }
    Ok(Resized {
        image: Image::with_channels(w, h, image.channels, data)?,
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
pub fn to_u8(image: &Image) -> image::GrayImage {
    let gray = image.gray();
    let data = gray.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::GrayImage::from_raw(image.width as u32, image.height as u32, data).expect("sized")
}

/// The image as 8-bit RGB (gray replicated), for writing colour images.
pub fn to_rgb8(image: &Image) -> image::RgbImage {
    let (planes, plane) = (image.planes(3), image.width * image.height);
    let data =
        (0..3 * plane).map(|i| (planes[(i % 3) * plane + i / 3].clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::RgbImage::from_raw(image.width as u32, image.height as u32, data).expect("sized")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinate_maps_are_inverse_and_centre_aligned() {
        let image = Image::new(40, 20, vec![0.5; 800]).unwrap();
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
