//! Built-in keypoint detectors. MAN is detector-oblivious: any of these (or a file from any
//! other detector) feeds the same model.

use image::{ImageBuffer, Luma};
use imageproc::corners::corners_fast9;
use imageproc::filter::gaussian_blur_f32;
use imageproc::gradients::{horizontal_sobel, vertical_sobel};

use super::load::to_u8;
use crate::choice::named_choices;
use crate::error::{Error, Result};
use crate::image::Image;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detector {
    /// FAST-9 corners (imageproc), scored by FAST's own score.
    Fast,
    /// Harris corners: det(M) − 0.04·tr(M)² of the smoothed structure tensor M.
    Harris,
    /// Shi-Tomasi corners: the smaller eigenvalue of the structure tensor.
    ShiTomasi,
    /// A regular grid, ignoring image content.
    Grid,
    /// The backbone's own keypoint score map (`alike` backbones): the same network serves
    /// as detector and γ. Needs the model, see `score_map_keypoints`.
    Alike,
    /// ALIKED's keypoints from an `aliked` backbone's score map, as ALIKED's DKD finds them
    /// (`dkd::dkd_keypoints`, sub-pixel). Needs the model.
    Aliked,
}

named_choices!(Detector, "detector", {
    Fast => "fast",
    Harris => "harris",
    ShiTomasi => "shi-tomasi",
    Grid => "grid",
    Alike => "alike",
    Aliked => "aliked",
});

/// Radius of the score map's non-maximum suppression and of the border it ignores.
pub const SCORE_MAP_RADIUS: usize = 2;
/// Score-map positions below this are never keypoints (ALIKE's map is ~0 on flat regions).
pub const SCORE_MAP_THRESHOLD: f32 = 0.01;

/// Radius of non-maximum suppression, in pixels.
const NMS_RADIUS: i64 = 4;
/// Intensity threshold of FAST, in 8-bit levels.
const FAST_THRESHOLD: u8 = 20;
/// σ of the structure tensor window, in pixels.
const TENSOR_SIGMA: f32 = 1.5;
/// Corners weaker than this fraction of the strongest response are dropped.
const RELATIVE_THRESHOLD: f32 = 1e-3;

/// Detects up to `max_keypoints` keypoints, strongest first (grid: row-major).
pub fn detect(image: &Image, detector: Detector, max_keypoints: usize) -> Result<Vec<[f32; 2]>> {
    if max_keypoints == 0 {
        return Err(Error::Argument("--max-keypoints must be positive".into()));
    }
    let (w, h) = (image.width, image.height);
    let scored: Vec<(usize, usize, f32)> = match detector {
        Detector::Grid => return Ok(grid(w, h, max_keypoints)),
        Detector::Fast => {
            let corners = corners_fast9(&to_u8(image), FAST_THRESHOLD);
            corners.into_iter().map(|c| (c.x as usize, c.y as usize, c.score)).collect()
        }
        Detector::Harris | Detector::ShiTomasi => {
            let response = structure_response(image, detector);
            response.iter().enumerate().map(|(i, &r)| (i % w, i / w, r)).collect()
        }
        Detector::Alike | Detector::Aliked => {
            return Err(Error::Argument(format!(
                "the {detector} detector reads the model's score map: resolve it with the model first"
            )))
        }
    };
    let max = scored.iter().map(|c| c.2).fold(0.0f32, f32::max);
    let strong: Vec<(usize, usize, f32)> =
        scored.into_iter().filter(|c| c.2 > 0.0 && c.2 >= RELATIVE_THRESHOLD * max).collect();
    Ok(suppress_and_pick(strong, w, h, max_keypoints, NMS_RADIUS))
}

/// Keypoints from a dense score map [H, W] (ALIKE's): the strongest positions above
/// `SCORE_MAP_THRESHOLD`, at least `SCORE_MAP_RADIUS` pixels from the border, each the
/// maximum of its (2r+1)² window, at most `max_keypoints`, strongest first.
pub fn score_map_keypoints(score: &[f32], (w, h): (usize, usize), max_keypoints: usize) -> Result<Vec<[f32; 2]>> {
    if max_keypoints == 0 {
        return Err(Error::Argument("max_keypoints must be positive".into()));
    }
    if score.len() != w * h {
        return Err(Error::Argument(format!("a score map of {} values is not {w}x{h}", score.len())));
    }
    let r = SCORE_MAP_RADIUS;
    let candidates = (r..h.saturating_sub(r))
        .flat_map(|y| (r..w.saturating_sub(r)).map(move |x| (x, y)))
        .map(|(x, y)| (x, y, score[y * w + x]))
        .filter(|c| c.2 > SCORE_MAP_THRESHOLD)
        .collect();
    Ok(suppress_and_pick(candidates, w, h, max_keypoints, r as i64))
}

/// Greedy non-maximum suppression: strongest first, each claims a (2r+1)² window. Ties are
/// broken by position so results do not depend on input order.
fn suppress_and_pick(
    mut candidates: Vec<(usize, usize, f32)>,
    w: usize,
    h: usize,
    k: usize,
    radius: i64,
) -> Vec<[f32; 2]> {
    candidates.sort_by(|a, b| b.2.total_cmp(&a.2).then((a.1, a.0).cmp(&(b.1, b.0))));
    let mut taken = vec![false; w * h];
    let mut picked = Vec::new();
    for (x, y, _) in candidates {
        if picked.len() == k {
            break;
        }
        if taken[y * w + x] {
            continue;
        }
        picked.push([x as f32, y as f32]);
        for yy in (y as i64 - radius).max(0)..=(y as i64 + radius).min(h as i64 - 1) {
            for xx in (x as i64 - radius).max(0)..=(x as i64 + radius).min(w as i64 - 1) {
                taken[yy as usize * w + xx as usize] = true;
            }
        }
    }
    picked
}

/// Harris or Shi-Tomasi response per pixel. imageproc has Sobel and Gaussian filters but no
/// Harris detector, so the structure tensor is assembled here from its filters.
fn structure_response(image: &Image, detector: Detector) -> Vec<f32> {
    let u8_image = to_u8(image);
    let (gx, gy) = (horizontal_sobel(&u8_image), vertical_sobel(&u8_image));
    let (w, h) = (image.width as u32, image.height as u32);
    let product = |f: &dyn Fn(f32, f32) -> f32| -> ImageBuffer<Luma<f32>, Vec<f32>> {
        ImageBuffer::from_fn(w, h, |x, y| {
            let (a, b) = (gx.get_pixel(x, y)[0] as f32 / 1020.0, gy.get_pixel(x, y)[0] as f32 / 1020.0);
            Luma([f(a, b)])
        })
    };
    let xx = gaussian_blur_f32(&product(&|a, _| a * a), TENSOR_SIGMA);
    let yy = gaussian_blur_f32(&product(&|_, b| b * b), TENSOR_SIGMA);
    let xy = gaussian_blur_f32(&product(&|a, b| a * b), TENSOR_SIGMA);
    let border = 3;
    (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| {
            if x < border || y < border || x + border >= w || y + border >= h {
                return 0.0; // Sobel responses at the border come from clamped pixels.
            }
            let (a, b, c) = (xx.get_pixel(x, y)[0], yy.get_pixel(x, y)[0], xy.get_pixel(x, y)[0]);
            match detector {
                Detector::Harris => a * b - c * c - 0.04 * (a + b) * (a + b),
                _ => 0.5 * (a + b) - (0.25 * (a - b) * (a - b) + c * c).sqrt(),
            }
        })
        .collect()
}

/// About `k` points on a regular grid with equal spacing in x and y, centred in the image.
fn grid(w: usize, h: usize, k: usize) -> Vec<[f32; 2]> {
    let spacing = ((w * h) as f64 / k as f64).sqrt().max(1.0);
    let cols = ((w as f64 / spacing).floor() as usize).max(1);
    let rows = ((h as f64 / spacing).floor() as usize).max(1);
    let (sx, sy) = (w as f64 / cols as f64, h as f64 / rows as f64);
    let mut points = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            points.push([((c as f64 + 0.5) * sx - 0.5) as f32, ((r as f64 + 0.5) * sy - 0.5) as f32]);
        }
    }
    points.truncate(k);
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A white square on black: its four corners are the only corners.
    fn square() -> Image {
        let (w, h) = (64, 48);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (20..40).contains(&x) && (12..32).contains(&y) {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        Image::new(w, h, data).unwrap()
    }

    #[test]
    fn corner_detectors_find_the_corners_of_a_square() {
        for detector in [Detector::Fast, Detector::Harris, Detector::ShiTomasi] {
            let points = detect(&square(), detector, 4).unwrap();
            assert_eq!(points.len(), 4, "{detector:?}: {points:?}");
            for corner in [[20.0, 12.0], [39.0, 12.0], [20.0, 31.0], [39.0, 31.0]] {
                let near = points.iter().any(|p| (p[0] - corner[0]).abs() <= 2.0 && (p[1] - corner[1]).abs() <= 2.0);
                assert!(near, "{detector:?} missed {corner:?}: {points:?}");
            }
        }
    }

    #[test]
    fn non_maximum_suppression_keeps_points_apart_and_limits_the_count() {
        let image =
            crate::image::Image::new(80, 80, (0..6400).map(|i| (((i % 80) / 5 + (i / 80) / 5) % 2) as f32).collect())
                .unwrap();
        let points = detect(&image, Detector::Harris, 50).unwrap();
        assert_eq!(points.len(), 50);
        for (i, a) in points.iter().enumerate() {
            for b in &points[i + 1..] {
                assert!((a[0] - b[0]).abs() > NMS_RADIUS as f32 || (a[1] - b[1]).abs() > NMS_RADIUS as f32);
            }
        }
    }

    #[test]
    fn grid_covers_the_image_and_flat_images_have_no_corners() {
        let points = detect(&square(), Detector::Grid, 48).unwrap();
        assert_eq!(points.len(), 48);
        assert!(points.iter().all(|p| p[0] >= 0.0 && p[0] < 64.0 && p[1] >= 0.0 && p[1] < 48.0));
        let flat = Image::new(32, 32, vec![0.5; 1024]).unwrap();
        assert!(detect(&flat, Detector::Harris, 10).unwrap().is_empty());
        assert!(detect(&flat, Detector::Fast, 10).unwrap().is_empty());
    }
}
