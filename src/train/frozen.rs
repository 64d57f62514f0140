//! Training the matcher on a frozen, pretrained γ (e.g. an imported ALIKE): γ never changes,
//! so it is run once per view of a fixed pool of homographic photo pairs, and its descriptors
//! at a generous set of candidate keypoints are cached (in memory and in the run's folder).
//! Every step then draws a fresh subset of the candidates of one pool pair, so the pool is
//! reused over epochs without the matcher seeing the same keypoint sets twice.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::data::photo_files;
use super::homographic::{PhotoPair, PhotoPairParams};
use super::labels::PairTruth;
use crate::error::{Error, Result};
use crate::graph::{build_graph, encode, ExportOptions, GraphKind};
use crate::image::Image;
use crate::output::write_atomic;
use crate::runtime::{Model, RuntimeKind};
use crate::vision::detect::{detect, Detector};
use crate::vision::load::{load_image, resize_longest};
use crate::weights::{load_model_dir, read_f32_tensors, write_f32_tensors, Param, Weights};

/// The frozen-γ part of a training config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrozenGamma {
    /// The model directory whose γ is used, unchanged (its backbone must equal the config's).
    pub backbone_from: PathBuf,
    /// Folder of photographs for the homographic pairs (see model/fetch-photos.sh).
    pub photos: PathBuf,
    /// File names in `photos` kept out of training: the validation pairs come from them.
    pub validation_photos: Vec<String>,
    /// Pairs in the cached pool.
    pub pool_pairs: usize,
    /// Candidate keypoints cached per view; each step draws `keypoints` of them.
    pub candidates: usize,
}

/// Photographs are cut to this longest side on loading: larger ones add memory, not content
/// at the scale the views sample them.
const PHOTO_LONG_SIDE: usize = 1024;
/// The pool's cache file in the run's folder.
pub const POOL_FILE: &str = "descriptor-pool.safetensors";
const POOL_KEY: &str = "man.descriptor_pool";

/// One pool pair: its seed (the pair is regenerated from it for the ground truth), and per
/// view the candidate keypoints and γ's descriptors there [candidates · D].
pub struct PoolPair {
    pub seed: u64,
    pub candidates: [Vec<[f32; 2]>; 2],
    pub descriptors: [Vec<f32>; 2],
}

/// The training and validation pools and what regenerates their pairs.
pub struct DescriptorPool {
    pub train: Vec<PoolPair>,
    pub validation: Vec<PoolPair>,
    train_photos: Vec<Image>,
    validation_photos: Vec<Image>,
    params: PhotoPairParams,
    pub descriptor_dim: usize,
}

/// What one step feeds the matcher.
pub struct PairInput {
    pub keypoints: [Vec<[f32; 2]>; 2],
    pub descriptors: [Vec<f32>; 2],
    pub image_size: (f32, f32),
    pub truth: PairTruth,
}

/// The γ parameters of `frozen.backbone_from`, checked against the config being trained.
pub fn backbone_params(frozen: &FrozenGamma, model: &crate::config::ModelConfig) -> Result<BTreeMap<String, Param>> {
    let source = load_model_dir(&frozen.backbone_from)?;
    if source.config.backbone != model.backbone || source.config.descriptor_dim != model.descriptor_dim {
        return Err(Error::config(
            frozen.backbone_from.display(),
            "its backbone (kind, widths, descriptor_dim) differs from the training config's model",
        ));
    }
    Ok(source.params().filter(|(n, _)| n.starts_with("backbone.")).map(|(n, p)| (n.to_string(), p.clone())).collect())
}

/// The photographs of `dir` named in `names` (`keep`) or all the others, as RGB.
fn load_photos(dir: &Path, names: &[String], keep: bool) -> Result<Vec<Image>> {
    let mut paths = photo_files(dir, "bash model/fetch-photos.sh")?;
    paths.retain(|p| names.iter().any(|n| p.file_name().is_some_and(|f| f == n.as_str())) == keep);
    if paths.is_empty() {
        return Err(Error::data(dir.display(), "no photographs for this split"));
    }
    paths.iter().map(|p| Ok(resize_longest(&load_image(p, 3)?, Some(PHOTO_LONG_SIDE))?.image)).collect()
}

impl DescriptorPool {
    /// Loads the pool from `cache` when it was made for these settings, or builds it with γ
    /// (the backbone graph of `weights` in tract) and writes it there.
    pub fn open(
        frozen: &FrozenGamma,
        weights: &Weights,
        size: (usize, usize),
        validation_pairs: usize,
        seed: u64,
        cache: &Path,
    ) -> Result<Self> {
        let params = PhotoPairParams::new(size.0, size.1);
        let train_photos = load_photos(&frozen.photos, &frozen.validation_photos, false)?;
        let validation_photos = load_photos(&frozen.photos, &frozen.validation_photos, true)?;
        let d = weights.config.descriptor_dim;
        let key =
            serde_json::json!({ "frozen": frozen, "size": size, "validation_pairs": validation_pairs, "seed": seed })
                .to_string();
        let mut pool = Self {
            train: Vec::new(),
            validation: Vec::new(),
            train_photos,
            validation_photos,
            params,
            descriptor_dim: d,
        };
        if let Some((train, validation)) = read_cache(cache, &key, d, seed)? {
            (pool.train, pool.validation) = (train, validation);
            return Ok(pool);
        }
        let bytes = encode(&build_graph(weights, &ExportOptions::new(GraphKind::Backbone))?);
        let gamma = Model::from_bytes(&bytes, "the frozen γ", RuntimeKind::Tract, 2)?.into_backbone()?;
        let bar = indicatif::ProgressBar::new((frozen.pool_pairs + validation_pairs) as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("caching γ's descriptors {bar:30} {pos}/{len} pairs, eta {eta}")
                .expect("a valid template"),
        );
        for (count, validation) in [(frozen.pool_pairs, false), (validation_pairs, true)] {
            for index in 0..count {
                let pair_seed = pair_seed(seed, index, validation);
                let photos = if validation { &pool.validation_photos } else { &pool.train_photos };
                let pair = PhotoPair::generate(photos, &pool.params, pair_seed);
                let mut rng = ChaCha8Rng::seed_from_u64(pair_seed ^ 0xC0FFEE);
                let mut candidates = Vec::new();
                let mut descriptors = Vec::new();
                for image in &pair.images {
                    let points = candidate_keypoints(image, frozen.candidates, &mut rng)?;
                    descriptors.push(gamma.describe(image, &points)?);
                    candidates.push(points);
                }
                let entry = PoolPair {
                    seed: pair_seed,
                    candidates: candidates.try_into().expect("two views"),
                    descriptors: descriptors.try_into().expect("two views"),
                };
                if validation {
                    pool.validation.push(entry)
                } else {
                    pool.train.push(entry)
                }
                bar.inc(1);
            }
        }
        bar.finish_and_clear();
        write_cache(cache, &key, &pool.train, &pool.validation)?;
        Ok(pool)
    }

    /// The matcher's input for pool pair `index` with `keypoints` of its candidates per view
    /// drawn by `draw` (a fresh subset every time it is drawn anew).
    pub fn input(&self, validation: bool, index: usize, keypoints: usize, draw: u64) -> PairInput {
        let (pairs, photos) =
            if validation { (&self.validation, &self.validation_photos) } else { (&self.train, &self.train_photos) };
        let entry = &pairs[index % pairs.len()];
        let pair = PhotoPair::generate(photos, &self.params, entry.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(draw);
        let d = self.descriptor_dim;
        let pick = |view: usize, rng: &mut ChaCha8Rng| {
            // Most of the draw from the strongest candidates (the detector's first ones, which
            // a detector run with K points would give, so both views share many), the rest
            // from all: fresh subsets that still hold the pair's correspondences.
            let count = entry.candidates[view].len();
            let strong = (keypoints * 9 / 8).min(count);
            let mut order: Vec<usize> = (0..strong).collect();
            order.shuffle(rng);
            order.truncate(keypoints * 7 / 8);
            let mut rest: Vec<usize> = (0..count).filter(|i| !order.contains(i)).collect();
            rest.shuffle(rng);
            order.extend(rest.into_iter().take(keypoints - order.len().min(keypoints)));
            order.truncate(keypoints);
            let kp: Vec<[f32; 2]> = order.iter().map(|&i| entry.candidates[view][i]).collect();
            let desc: Vec<f32> =
                order.iter().flat_map(|&i| entry.descriptors[view][i * d..(i + 1) * d].iter().copied()).collect();
            (kp, desc)
        };
        let (kp0, d0) = pick(0, &mut rng);
        let (kp1, d1) = pick(1, &mut rng);
        let truth = pair.truth([&kp0, &kp1]);
        PairInput {
            keypoints: [kp0, kp1],
            descriptors: [d0, d1],
            image_size: (self.params.width as f32, self.params.height as f32),
            truth,
        }
    }
}

fn pair_seed(seed: u64, index: usize, validation: bool) -> u64 {
    let stream = if validation { 0x5EED_0F7E_5700 } else { 0 };
    (seed ^ stream).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index as u64
}

/// Harris corners for three quarters of `count` and uniform random points for the rest, as
/// the keypoints a user's detector gives and the grid-like ones MAN must also serve.
fn candidate_keypoints(image: &Image, count: usize, rng: &mut ChaCha8Rng) -> Result<Vec<[f32; 2]>> {
    let random = count / 4;
    let mut points = detect(&image.gray(), Detector::Harris, count - random)?;
    let (w, h) = (image.width as f32, image.height as f32);
    while points.len() < count {
        points.push([rng.random_range(0.0..w - 1.0), rng.random_range(0.0..h - 1.0)]);
    }
    Ok(points)
}

fn read_cache(path: &Path, key: &str, d: usize, seed: u64) -> Result<Option<(Vec<PoolPair>, Vec<PoolPair>)>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (metadata, mut tensors) = read_f32_tensors(&bytes, &path.display().to_string())?;
    if metadata.get(POOL_KEY).map(String::as_str) != Some(key) {
        return Ok(None); // made for other settings: rebuilt and replaced
    }
    let mut split = |prefix: &str, validation: bool| -> Result<Vec<PoolPair>> {
        let mut out = Vec::new();
        while tensors.contains_key(&format!("{prefix}.{}.0.keypoints", out.len())) {
            let index = out.len();
            let mut view = |v: usize| -> Result<(Vec<[f32; 2]>, Vec<f32>)> {
                let mut take = |what: &str| {
                    let name = format!("{prefix}.{index}.{v}.{what}");
                    tensors.remove(&name).ok_or_else(|| Error::weights(path.display(), format!("missing `{name}`")))
                };
                let (kp, desc) = (take("keypoints")?, take("descriptors")?);
                if desc.data.len() != kp.data.len() / 2 * d {
                    return Err(Error::weights(
                        path.display(),
                        format!("pool pair {index}: descriptors of the wrong width"),
                    ));
                }
                Ok((kp.data.chunks_exact(2).map(|p| [p[0], p[1]]).collect(), desc.data))
            };
            let (k0, d0) = view(0)?;
            let (k1, d1) = view(1)?;
            out.push(PoolPair {
                seed: pair_seed(seed, index, validation),
                candidates: [k0, k1],
                descriptors: [d0, d1],
            });
        }
        Ok(out)
    };
    Ok(Some((split("train", false)?, split("validation", true)?)))
}

fn write_cache(path: &Path, key: &str, train: &[PoolPair], validation: &[PoolPair]) -> Result<()> {
    let mut tensors = BTreeMap::new();
    for (prefix, pairs) in [("train", train), ("validation", validation)] {
        for (index, pair) in pairs.iter().enumerate() {
            for v in 0..2 {
                let kp: Vec<f32> = pair.candidates[v].iter().flatten().copied().collect();
                let count = pair.candidates[v].len();
                tensors.insert(format!("{prefix}.{index}.{v}.keypoints"), Param { shape: vec![count, 2], data: kp });
                let d = pair.descriptors[v].len() / count.max(1);
                tensors.insert(
                    format!("{prefix}.{index}.{v}.descriptors"),
                    Param { shape: vec![count, d], data: pair.descriptors[v].clone() },
                );
            }
        }
    }
    write_atomic(path, &write_f32_tensors(&tensors, POOL_KEY, key.to_string())?)
}
