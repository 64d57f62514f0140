//! Training samples: a generated scene pair, photometrically augmented, with keypoints from
//! one detector plus random points, and their ground truth.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::labels::PairTruth;
use super::scene::{ScenePair, SceneParams, TexturePool};
use crate::error::{Error, Result};
use crate::image::Image;
use crate::vision::detect::{detect, Detector};
use crate::vision::load::load_gray;

/// How samples are drawn.
#[derive(Clone, Debug)]
pub struct SampleParams {
    pub scene: SceneParams,
    /// Keypoints per image.
    pub keypoints: usize,
    /// Share of them drawn uniformly at random instead of by the detector.
    pub random_fraction: f64,
    pub detector: Detector,
    pub augment: bool,
}

pub struct Sample {
    pub pair: ScenePair,
    /// The images the model sees (augmented).
    pub images: [Image; 2],
    pub keypoints: [Vec<[f32; 2]>; 2],
    pub truth: PairTruth,
}

impl Sample {
    /// Sample number `index` of the stream `seed`: the same inputs give the same sample.
    pub fn generate(params: &SampleParams, textures: &TexturePool, seed: u64, index: u64) -> Result<Self> {
        let seed = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index;
        let pair = ScenePair::generate(&params.scene, textures, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA5A5);
        let images = [0, 1].map(|i| {
            let image = pair.views[i].image.clone();
            if params.augment {
                augment(image, &mut rng)
            } else {
                image
            }
        });
        let keypoints = [keypoints(&images[0], params, &mut rng)?, keypoints(&images[1], params, &mut rng)?];
        let truth = PairTruth::new(&pair, [&keypoints[0], &keypoints[1]]);
        Ok(Self { pair, images, keypoints, truth })
    }
}

fn keypoints(image: &Image, params: &SampleParams, rng: &mut ChaCha8Rng) -> Result<Vec<[f32; 2]>> {
    let random = (params.keypoints as f64 * params.random_fraction).round() as usize;
    let mut points = detect(image, params.detector, (params.keypoints - random).max(1))?;
    let (w, h) = (image.width as f32, image.height as f32);
    while points.len() < params.keypoints {
        points.push([rng.random_range(0.0..w - 1.0), rng.random_range(0.0..h - 1.0)]);
    }
    Ok(points)
}

/// Brightness, contrast, gamma and sensor noise, drawn per image.
fn augment(mut image: Image, rng: &mut ChaCha8Rng) -> Image {
    let gain: f32 = rng.random_range(0.7..1.3);
    let offset: f32 = rng.random_range(-0.12..0.12);
    let gamma: f32 = rng.random_range(0.7..1.4);
    let noise = Normal::new(0.0f32, rng.random_range(0.0..0.025)).expect("finite sigma");
    for v in &mut image.data {
        let shaded = (v.clamp(0.0, 1.0).powf(gamma) * gain + offset + noise.sample(rng)).clamp(0.0, 1.0);
        *v = shaded;
    }
    image
}

/// Every image file (png, jpg) directly in `dir`, grayscale, sorted by name; cut to at most
/// 512×512 from the centre so one photo does not dominate memory.
pub fn load_photos(dir: &Path) -> Result<Vec<Image>> {
    let paths = photo_files(dir, "bash model/fetch-textures.sh")?;
    if paths.is_empty() {
        return Err(Error::data(format!("texture folder {}", dir.display()), "no png or jpg images in it"));
    }
    paths.iter().map(|p| load_gray(p).map(|image| centre_crop(&image, 512))).collect()
}

/// The png and jpg files directly in `dir`, sorted by name; `fetch` is the script that fills
/// the folder, named when it is missing.
pub fn photo_files(dir: &Path, fetch: &str) -> Result<Vec<std::path::PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| {
        Error::data(format!("photo folder {}", dir.display()), format!("{e} (run `{fetch}` to fetch the photos)"))
    })?;
    let mut paths: Vec<_> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| matches!(x.to_str(), Some("png" | "jpg" | "jpeg"))))
        .collect();
    paths.sort();
    Ok(paths)
}

fn centre_crop(image: &Image, side: usize) -> Image {
    let (w, h) = (image.width.min(side), image.height.min(side));
    let (x0, y0) = ((image.width - w) / 2, (image.height - h) / 2);
    let data = (0..h).flat_map(|y| image.data[(y0 + y) * image.width + x0..][..w].iter().copied()).collect();
    Image { width: w, height: h, channels: 1, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_deterministic_and_carry_positives() {
        let params = SampleParams {
            scene: SceneParams { width: 128, height: 96 },
            keypoints: 96,
            random_fraction: 0.25,
            detector: Detector::Harris,
            augment: true,
        };
        let textures = TexturePool::new(Vec::new(), 4, 1);
        let a = Sample::generate(&params, &textures, 5, 0).unwrap();
        let b = Sample::generate(&params, &textures, 5, 0).unwrap();
        assert_eq!(a.images[1].data, b.images[1].data);
        assert_eq!(a.keypoints, b.keypoints);
        assert_eq!(a.keypoints[0].len(), 96);
        let c = Sample::generate(&params, &textures, 5, 1).unwrap();
        assert_ne!(a.keypoints[0], c.keypoints[0]);
        let positives: usize =
            (0..8).map(|i| Sample::generate(&params, &textures, 9, i).unwrap().truth.targets.positives.len()).sum();
        assert!(positives >= 8 * 5, "only {positives} positives in 8 pairs");
    }
}
