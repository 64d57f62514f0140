//! Procedural images with exact geometry, for tests and demos: a multi-scale texture and its
//! warp by a known homography. Everything here is the project's own rendering.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::homography::Homography;
use crate::image::Image;

/// A texture of random blobs and edges at several scales: corners everywhere, no repeats.
pub fn texture(width: usize, height: usize, seed: u64) -> Image {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut data = vec![0.5f32; width * height];
    let shapes = (width * height / 300).max(8);
    for _ in 0..shapes {
        let (cx, cy) = (rng.random_range(0.0..width as f32), rng.random_range(0.0..height as f32));
        let (rx, ry) = (rng.random_range(2.0..width as f32 / 6.0), rng.random_range(2.0..height as f32 / 6.0));
        let value: f32 = rng.random_range(0.0..1.0);
        let square = rng.random_bool(0.5);
        let (x0, x1) = (((cx - rx).max(0.0)) as usize, ((cx + rx).min(width as f32 - 1.0)) as usize);
        let (y0, y1) = (((cy - ry).max(0.0)) as usize, ((cy + ry).min(height as f32 - 1.0)) as usize);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = ((x as f32 - cx) / rx, (y as f32 - cy) / ry);
                if square || dx * dx + dy * dy <= 1.0 {
                    data[y * width + x] = value;
                }
            }
        }
    }
    Image { width, height, channels: 1, data }
}

/// Renders `image` seen through `h` (which maps source pixels to target pixels): each target
/// pixel samples the source at h⁻¹·p, bilinearly; outside the source it is black.
pub fn warp(image: &Image, h: &Homography, width: usize, height: usize) -> Image {
    let inverse = h.inverse().expect("an invertible homography");
    let mut data = vec![0.0f32; width * height];
    for y in 0..height {
        for x in 0..width {
            if let Some([sx, sy]) = inverse.map([x as f64, y as f64]) {
                data[y * width + x] = bilinear(image, sx, sy);
            }
        }
    }
    Image { width, height, channels: 1, data }
}

fn bilinear(image: &Image, x: f64, y: f64) -> f32 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let at = |xi: f64, yi: f64| {
        if xi < 0.0 || yi < 0.0 || xi >= image.width as f64 || yi >= image.height as f64 {
            0.0
        } else {
            image.data[yi as usize * image.width + xi as usize]
        }
    };
    let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1.0, y0) * fx;
    let bottom = at(x0, y0 + 1.0) * (1.0 - fx) + at(x0 + 1.0, y0 + 1.0) * fx;
    top * (1.0 - fy) + bottom * fy
}
