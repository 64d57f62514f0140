//! Homographic pairs of real photographs, for training the matcher on a frozen γ: one region
//! of a photograph seen by two views, each a random homography of it (rotation, scale and
//! strong perspective), photometrically augmented, with occluding patches. The ground truth
//! is exact: keypoints map by the homography, and a keypoint is seen in the other view when
//! it lands inside it and on no patch (in either view). The pair is planar, so it has no depth
//! regions: L_dee is skipped on it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::labels::{match_targets, KeypointTruth, PairTruth};
use crate::geometry::homography::{dlt, Homography};
use crate::geometry::linalg::mul;
use crate::image::Image;

/// How views are drawn: their size and how far the two may differ.
#[derive(Clone, Debug)]
pub struct PhotoPairParams {
    pub width: usize,
    pub height: usize,
    pub change: ViewChange,
}

impl PhotoPairParams {
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, change: ViewChange::default() }
    }
}

/// How far the two views of a homographic pair may differ, as a training config states it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewChange {
    /// Largest rotation of view 1 against view 0, radians.
    pub max_rotation: f64,
    /// Largest scale change between the views (view 1 sees up to this much more or less).
    pub max_scale: f64,
    /// Corner displacement of each view, as a share of its size: the perspective strength.
    pub perspective: f64,
}

impl Default for ViewChange {
    fn default() -> Self {
        Self { max_rotation: 1.0, max_scale: 2.0, perspective: 0.2 }
    }
}

pub struct PhotoPair {
    /// The two RGB views.
    pub images: [Image; 2],
    /// Maps view-0 pixels to view-1 pixels.
    pub h01: Homography,
    /// Per view, true where an occluding patch covers the photograph.
    pub occluded: [Vec<bool>; 2],
}

impl PhotoPair {
    /// Pair `seed` from `photos` (RGB).
    pub fn generate(photos: &[Image], params: &PhotoPairParams, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let photo = &photos[rng.random_range(0..photos.len())];
        let (w, h) = (params.width as f64, params.height as f64);
        // The region of the photo view 0 sees: centred at a random point, its size a random
        // share of the photo; view 1 sees the same centre, rotated and rescaled.
        let (pw, ph) = (photo.width as f64, photo.height as f64);
        let size0 = rng.random_range(0.35..0.8) * pw.min(ph * w / h);
        let scale = params.change.max_scale.powf(rng.random_range(-1.0..1.0));
        let rotation = rng.random_range(-params.change.max_rotation..params.change.max_rotation);
        let centre = [pw * rng.random_range(0.35..0.65), ph * rng.random_range(0.35..0.65)];
        let views = [(size0, 0.0), (size0 / scale, rotation)]
            .map(|(size, angle)| view_homography(centre, size, angle, params, &mut rng));
        let h01 = Homography(mul(&views[1].0, &views[0].inverse().expect("a view homography is invertible").0));
        let images = views.map(|hk| augment(warp_rgb(photo, &hk, params.width, params.height), &mut rng));
        let mut occluded = [vec![false; params.width * params.height], vec![false; params.width * params.height]];
        let mut images = images;
        for (image, mask) in images.iter_mut().zip(&mut occluded) {
            occlude(image, mask, &mut rng);
        }
        Self { images, h01, occluded }
    }

    /// The ground truth of keypoints in both views (design §6 on the exact homography).
    pub fn truth(&self, keypoints: [&[[f32; 2]]; 2]) -> PairTruth {
        let h10 = self.h01.inverse().expect("invertible");
        let (w, h) = (self.images[0].width, self.images[0].height);
        let seen = |from: usize, hom: &Homography, kp: &[[f32; 2]]| -> Vec<KeypointTruth> {
            kp.iter()
                .map(|&[x, y]| {
                    let on_patch = |view: usize, p: [f64; 2]| {
                        let (xi, yi) = (p[0].round(), p[1].round());
                        xi < 0.0
                            || yi < 0.0
                            || xi >= w as f64
                            || yi >= h as f64
                            || self.occluded[view][yi as usize * w + xi as usize]
                    };
                    let own = [x as f64, y as f64];
                    let seen_at = hom
                        .map(own)
                        .filter(|p| p[0] > -0.5 && p[1] > -0.5 && p[0] < w as f64 - 0.5 && p[1] < h as f64 - 0.5)
                        .filter(|&p| !on_patch(from, own) && !on_patch(1 - from, p))
                        .map(|p| (p, 1.0));
                    // Planar: every point has a (nominal) depth, so unseen points are dustbins.
                    KeypointTruth { depth: Some(1.0), seen_at }
                })
                .collect()
        };
        let truth = [seen(0, &self.h01, keypoints[0]), seen(1, &h10, keypoints[1])];
        let targets = match_targets(keypoints, [&truth[0], &truth[1]]);
        PairTruth::planar(truth, targets)
    }
}

/// The homography from photo pixels to a view of `size` photo pixels across (along its
/// width) around `centre`, turned by `angle`, each corner displaced by up to
/// `perspective` of the view's size.
fn view_homography(
    centre: [f64; 2],
    size: f64,
    angle: f64,
    params: &PhotoPairParams,
    rng: &mut ChaCha8Rng,
) -> Homography {
    let (w, h) = (params.width as f64, params.height as f64);
    let half = [size / 2.0, size / 2.0 * h / w];
    let (c, s) = (angle.cos(), angle.sin());
    let corners = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]];
    let photo: Vec<[f64; 2]> = corners
        .iter()
        .map(|[u, v]| {
            let strength = params.change.perspective;
            let jitter = [rng.random_range(-1.0..1.0) * strength, rng.random_range(-1.0..1.0) * strength];
            let (dx, dy) = ((u + jitter[0]) * half[0], (v + jitter[1]) * half[1]);
            [centre[0] + c * dx - s * dy, centre[1] + s * dx + c * dy]
        })
        .collect();
    let view: Vec<[f64; 2]> =
        corners.iter().map(|[u, v]| [(u + 1.0) / 2.0 * w - 0.5, (v + 1.0) / 2.0 * h - 0.5]).collect();
    Homography(dlt(&photo, &view).expect("four corners in general position"))
}

/// The photo seen through `h` (photo → view), bilinear per channel; black outside it.
fn warp_rgb(photo: &Image, h: &Homography, width: usize, height: usize) -> Image {
    let inverse = h.inverse().expect("invertible");
    let plane = photo.width * photo.height;
    let mut data = vec![0.0f32; 3 * width * height];
    for y in 0..height {
        for x in 0..width {
            let Some([sx, sy]) = inverse.map([x as f64, y as f64]) else { continue };
            if sx < 0.0 || sy < 0.0 || sx > (photo.width - 1) as f64 || sy > (photo.height - 1) as f64 {
                continue;
            }
            let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(photo.width - 1), (y0 + 1).min(photo.height - 1));
            let (fx, fy) = ((sx - x0 as f64) as f32, (sy - y0 as f64) as f32);
            for c in 0..photo.channels.min(3) {
                let at = |xi: usize, yi: usize| photo.data[c * plane + yi * photo.width + xi];
                let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
                let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
                data[c * width * height + y * width + x] = top * (1.0 - fy) + bottom * fy;
            }
        }
    }
    Image::with_channels(width, height, 3, data).expect("sized")
}

/// Brightness, contrast, gamma, colour balance and sensor noise, drawn per view.
fn augment(mut image: Image, rng: &mut ChaCha8Rng) -> Image {
    let gain: f32 = rng.random_range(0.6..1.4);
    let offset: f32 = rng.random_range(-0.12..0.12);
    let gamma: f32 = rng.random_range(0.7..1.4);
    let noise = Normal::new(0.0f32, rng.random_range(0.0..0.03)).expect("finite sigma");
    let plane = image.width * image.height;
    for c in 0..image.channels {
        let tint: f32 = rng.random_range(0.9..1.1);
        for v in &mut image.data[c * plane..(c + 1) * plane] {
            *v = (v.clamp(0.0, 1.0).powf(gamma) * gain * tint + offset + noise.sample(rng)).clamp(0.0, 1.0);
        }
    }
    image
}

/// Up to three flat-coloured rectangles over the view, recorded in `mask`.
fn occlude(image: &mut Image, mask: &mut [bool], rng: &mut ChaCha8Rng) {
    let (w, h) = (image.width, image.height);
    for _ in 0..rng.random_range(0..=3) {
        let (rw, rh) = (rng.random_range(w / 10..w / 4), rng.random_range(h / 10..h / 4));
        let (x0, y0) = (rng.random_range(0..w - rw), rng.random_range(0..h - rh));
        let colour: [f32; 3] = [rng.random(), rng.random(), rng.random()];
        for y in y0..y0 + rh {
            for x in x0..x0 + rw {
                mask[y * w + x] = true;
                for (c, value) in colour.iter().enumerate().take(image.channels) {
                    image.data[c * w * h + y * w + x] = *value;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn photo() -> Image {
        let gray = crate::vision::synthetic::texture(400, 300, 3);
        Image::with_channels(400, 300, 3, gray.data.repeat(3)).unwrap()
    }

    /// A keypoint and its mapped position see the same photo pixel in both views (away from
    /// patches), and the truth makes them positives.
    #[test]
    fn the_homography_maps_view_0_onto_view_1() {
        let mut params = PhotoPairParams::new(160, 120);
        params.change.max_rotation = 0.5;
        let pair = PhotoPair::generate(&[photo()], &params, 11);
        let kp0: Vec<[f32; 2]> =
            (0..60).map(|i| [20.0 + (i % 10) as f32 * 12.0, 20.0 + (i / 10) as f32 * 14.0]).collect();
        let kp1: Vec<[f32; 2]> = kp0
            .iter()
            .filter_map(|&[x, y]| pair.h01.map([x as f64, y as f64]).map(|p| [p[0] as f32, p[1] as f32]))
            .collect();
        assert_eq!(kp1.len(), kp0.len());
        let truth = pair.truth([&kp0, &kp1]);
        let seen = truth.keypoints[0].iter().filter(|t| t.overlap()).count();
        // Every keypoint seen in view 1 is its own mapped twin's positive.
        assert!(seen > 10, "only {seen} keypoints seen");
        assert_eq!(truth.targets.positives.len(), seen);
        assert!(truth.targets.positives.iter().all(|&(i, j)| i == j));
        assert!(truth.depth_targets(0).indices.is_empty(), "planar pairs have no depth targets");
    }
}
