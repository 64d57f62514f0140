//! Training the matcher on a frozen, pretrained γ (e.g. an imported ALIKE): γ never changes,
//! so it is run once per view of a fixed pool of pairs (homographic photo pairs, and
//! generated 3D scenes textured with the same photographs), and its descriptors at a generous
//! set of candidate keypoints are cached (in memory and in the run's folder).
//! Every step then draws a fresh subset of the candidates of one pool pair, so the pool is
//! reused over epochs without the matcher seeing the same keypoint sets twice.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::data::photo_files;
use super::homographic::{PhotoPair, PhotoPairParams, ViewChange};
use super::labels::PairTruth;
use super::scene::{Motion, ScenePair, SceneParams, TexturePool, View};
use crate::error::{Error, Result};
use crate::graph::{build_graph, encode, ExportOptions, GraphKind};
use crate::image::Image;
use crate::layout::Layout;
use crate::output::write_atomic;
use crate::runtime::{Model, RuntimeOptions};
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
    /// Start the matcher as mutual nearest neighbours on γ's descriptors instead of at random.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nearest_neighbour_start: Option<NearestNeighbourStart>,
    /// Generated 3D scene pairs in the pool besides the `pool_pairs` homographic ones: the
    /// piecewise-planar worlds of `scene.rs` textured with the same photographs (in gray),
    /// alternately with the small camera motion and the wide one (up to ±1 rad of roll and
    /// 2× zoom). They carry what a homography cannot: parallax, surfaces hiding one another,
    /// and the depth regions L_dee needs. The validation pairs get the same share of them.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub scene_pairs: usize,
    /// Start the matcher from the matcher of this model directory (the same model config)
    /// instead of at random or `nearest_neighbour_start`: a warm start, e.g. from an earlier
    /// default trained on other data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matcher_from: Option<PathBuf>,
    /// How far the views of the homographic pairs (training and validation) may differ;
    /// absent, up to 1 rad of rotation, 2× scale and 0.2 perspective.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view_change: Option<ViewChange>,
}

fn is_zero(value: &usize) -> bool {
    *value == 0
}

/// A matcher that starts where a frozen γ's descriptors already are: every residual branch
/// (the keypoint encoder's and each GNN layer's last Linear) at zero, `final_proj` the
/// identity and each arm MLP the identity through its ReLU (`[I; −I]` then `[I, −I]`, so its
/// hidden width must be 2·D) scaled so that every score matrix is `score_scale` times the
/// cosine of the two descriptors. Sinkhorn on that is a soft mutual nearest neighbour, so
/// training starts from what nn-mutual already finds rather than from noise, which a 2-core
/// budget of a few thousand steps cannot climb out of.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NearestNeighbourStart {
    /// The score of two equal descriptors.
    pub score_scale: f32,
    /// The dustbin score of every arm.
    pub bin_score: f32,
}

impl NearestNeighbourStart {
    /// Sets the matcher parameters of `params` (γ's are left alone).
    pub fn apply(&self, layout: &Layout, d: usize, params: &mut BTreeMap<String, Param>) -> Result<()> {
        let mut set = |name: String, f: &dyn Fn(usize, usize) -> f32| {
            let param = params.get_mut(&name).expect("the layout's parameter");
            let cols = param.shape.get(1).copied().unwrap_or(1);
            for (i, v) in param.data.iter_mut().enumerate() {
                *v = f(i / cols, i % cols);
            }
        };
        let zero = |_: usize, _: usize| 0.0;
        let last = |mlp: &crate::layout::Mlp| mlp.layers().last().expect("an MLP has layers").0;
        for mlp in std::iter::once(&layout.kenc).chain(layout.gnn.iter().map(|l| &l.mlp)) {
            set(format!("{}.weight", last(mlp)), &zero);
            set(format!("{}.bias", last(mlp)), &zero);
        }
        set(format!("{}.weight", layout.final_proj), &|r, c| if r == c { 1.0 } else { 0.0 });
        set(format!("{}.bias", layout.final_proj), &zero);
        // S = a·b / √D with a = g·x, b = g·y: g² / √D = score_scale for unit descriptors.
        let gain = (self.score_scale * (d as f32).sqrt()).sqrt();
        for (_, mlp) in &layout.arm_mlps {
            if mlp.dims != [d, 2 * d, d] {
                return Err(Error::config(
                    "nearest_neighbour_start",
                    format!(
                        "needs arm MLPs of widths [{d}, {}, {d}] (arm_widths [{}]), not {:?}",
                        2 * d,
                        2 * d,
                        mlp.dims
                    ),
                ));
            }
            let names: Vec<String> = mlp.layers().map(|(name, _, _)| name).collect();
            set(format!("{}.weight", names[0]), &|r, c| {
                if r % d == c {
                    if r < d {
                        1.0
                    } else {
                        -1.0
                    }
                } else {
                    0.0
                }
            });
            set(format!("{}.weight", names[1]), &|r, c| {
                if c % d == r {
                    if c < d {
                        gain
                    } else {
                        -gain
                    }
                } else {
                    0.0
                }
            });
            for name in &names {
                set(format!("{name}.bias"), &zero);
            }
        }
        for arm in &layout.arms {
            set(arm.bin_score(), &|_, _| self.bin_score);
        }
        Ok(())
    }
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
    /// What the training and the validation pairs are made of.
    sources: [Sources; 2],
    params: PhotoPairParams,
    scene: SceneParams,
    pub descriptor_dim: usize,
}

/// The photographs of one split and how its pairs are made of them: pairs
/// `0..homographic` homographic, the rest generated scenes textured with the photographs.
struct Sources {
    photos: Vec<Image>,
    textures: TexturePool,
    homographic: usize,
}

impl Sources {
    fn new(photos: Vec<Image>, homographic: usize, seed: u64) -> Self {
        let textures = TexturePool::new(photos.iter().map(|p| p.gray().into_owned()).collect(), 0, seed);
        Self { photos, textures, homographic }
    }

    /// The camera motion of scene pair `index`, alternately small and wide; `None` for a
    /// homographic pair.
    fn motion(&self, index: usize) -> Option<Motion> {
        let scene = index.checked_sub(self.homographic)?;
        Some(if scene % 2 == 0 { Motion::Small } else { Motion::Wide })
    }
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

/// The matcher parameters of `frozen.matcher_from`, checked name by name and shape by shape
/// against those of the config being trained (`fresh`).
pub fn matcher_params(from: &Path, fresh: &BTreeMap<String, Param>) -> Result<BTreeMap<String, Param>> {
    let source = load_model_dir(from)?;
    let theirs: BTreeMap<&str, &Param> = source.params().collect();
    fresh
        .iter()
        .filter(|(name, _)| !name.starts_with("backbone."))
        .map(|(name, ours)| match theirs.get(name.as_str()) {
            Some(p) if p.shape == ours.shape => Ok((name.clone(), (*p).clone())),
            _ => Err(Error::config(
                from.display(),
                format!("its matcher differs from the training config's model at `{name}` (matcher_from needs the same model)"),
            )),
        })
        .collect()
}

/// The validation photographs of `frozen`, as RGB, cut as training cuts them.
pub fn validation_photos(frozen: &FrozenGamma) -> Result<Vec<Image>> {
    load_photos(&frozen.photos, &frozen.validation_photos, true)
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
    /// (the descriptors graph of `weights` in tract) and writes it there.
    pub fn open(
        frozen: &FrozenGamma,
        weights: &Weights,
        size: (usize, usize),
        validation_pairs: usize,
        seed: u64,
        cache: &Path,
    ) -> Result<Self> {
        let train_photos = load_photos(&frozen.photos, &frozen.validation_photos, false)?;
        let d = weights.config.descriptor_dim;
        let key =
            serde_json::json!({ "frozen": frozen, "size": size, "validation_pairs": validation_pairs, "seed": seed })
                .to_string();
        let validation_scenes = validation_pairs * frozen.scene_pairs / frozen.pool_pairs.max(1);
        let mut pool = Self {
            train: Vec::new(),
            validation: Vec::new(),
            sources: [
                Sources::new(train_photos, frozen.pool_pairs, seed),
                Sources::new(validation_photos(frozen)?, validation_pairs, seed),
            ],
            params: PhotoPairParams { width: size.0, height: size.1, change: frozen.view_change.unwrap_or_default() },
            scene: SceneParams { width: size.0, height: size.1 },
            descriptor_dim: d,
        };
        if let Some((train, validation)) = read_cache(cache, &key, d, seed)? {
            (pool.train, pool.validation) = (train, validation);
            return Ok(pool);
        }
        let bytes = encode(&build_graph(weights, &ExportOptions::new(GraphKind::Descriptors))?);
        let gamma = Model::from_bytes(&bytes, "the frozen γ", &RuntimeOptions::tract(2))?.into_descriptors()?;
        let counts = [frozen.pool_pairs + frozen.scene_pairs, validation_pairs + validation_scenes];
        let bar = indicatif::ProgressBar::new((counts[0] + counts[1]) as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("caching γ's descriptors {bar:30} {pos}/{len} pairs, eta {eta}")
                .expect("a valid template"),
        );
        for (count, validation) in [(counts[0], false), (counts[1], true)] {
            for index in 0..count {
                let pair_seed = pair_seed(seed, index, validation);
                let images = pool.images(validation, index, pair_seed);
                let mut rng = ChaCha8Rng::seed_from_u64(pair_seed ^ 0xC0FFEE);
                let mut candidates = Vec::new();
                let mut descriptors = Vec::new();
                for image in &images {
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

    /// The two views of pair `index` of a split (RGB photographs, gray scenes).
    fn images(&self, validation: bool, index: usize, seed: u64) -> [Image; 2] {
        let sources = &self.sources[validation as usize];
        match sources.motion(index) {
            None => PhotoPair::generate(&sources.photos, &self.params, seed).images,
            Some(motion) => {
                ScenePair::generate_with(&self.scene, &sources.textures, seed, motion).views.map(|v| v.image)
            }
        }
    }

    /// The ground truth of `keypoints` in pair `index` of a split, regenerated from its seed
    /// (a scene's world and cameras without its images).
    fn truth(&self, validation: bool, index: usize, seed: u64, keypoints: [&[[f32; 2]]; 2]) -> PairTruth {
        let sources = &self.sources[validation as usize];
        match sources.motion(index) {
            None => PhotoPair::generate(&sources.photos, &self.params, seed).truth(keypoints),
            Some(motion) => {
                let (world, cameras) = ScenePair::stage(&self.scene, &sources.textures, seed, motion);
                let depths = cameras.each_ref().map(|c| View::depth_map(&world, c));
                PairTruth::of_scene(&world, cameras.each_ref(), [&depths[0], &depths[1]], keypoints)
            }
        }
    }

    /// The matcher's input for pool pair `index` with `keypoints` of its candidates per view
    /// drawn by `draw` (a fresh subset every time it is drawn anew).
    pub fn input(&self, validation: bool, index: usize, keypoints: usize, draw: u64) -> PairInput {
        let pairs = if validation { &self.validation } else { &self.train };
        let index = index % pairs.len();
        let entry = &pairs[index];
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
        let truth = self.truth(validation, index, entry.seed, [&kp0, &kp1]);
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

#[cfg(test)]
mod tests {
    use rand_distr::{Distribution, Normal};

    use super::*;
    use crate::config::ModelConfig;

    /// The nearest-neighbour start matches what mutual nearest neighbours on the descriptors
    /// match: image 1 holds image 0's descriptors shuffled and slightly perturbed, plus
    /// descriptors of points image 0 does not have, which must stay unmatched.
    #[test]
    fn nearest_neighbour_start_matches_the_mutual_nearest_neighbours() {
        let mut config = ModelConfig::preset("tiny").unwrap();
        let d = config.descriptor_dim;
        config.arm_widths = vec![2 * d];
        let weights = Weights::init(&config, 1).unwrap();
        let mut params: BTreeMap<String, Param> = weights.params().map(|(n, p)| (n.to_string(), p.clone())).collect();
        let start = NearestNeighbourStart { score_scale: 30.0, bin_score: 15.0 };
        start.apply(&weights.layout, d, &mut params).unwrap();
        let weights = Weights::from_params(config.clone(), params).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let unit = |v: Vec<f32>| {
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.into_iter().map(|x| x / norm).collect::<Vec<f32>>()
        };
        let normal = Normal::new(0.0f32, 1.0).unwrap();
        let (m, extra) = (12, 5);
        let desc0: Vec<Vec<f32>> = (0..m).map(|_| unit((0..d).map(|_| normal.sample(&mut rng)).collect())).collect();
        let mut order: Vec<usize> = (0..m).collect();
        order.shuffle(&mut rng);
        let mut desc1: Vec<Vec<f32>> = order
            .iter()
            .map(|&i| unit(desc0[i].iter().map(|x| x + 0.05 * normal.sample(&mut rng)).collect()))
            .collect();
        desc1.extend((0..extra).map(|_| unit((0..d).map(|_| normal.sample(&mut rng)).collect())));
        let keypoints = |n: usize| (0..n).map(|i| [3.0 + i as f32, 5.0]).collect::<Vec<_>>();
        let (kp0, kp1) = (keypoints(m), keypoints(m + extra));
        let bytes = encode(&build_graph(&weights, &ExportOptions::new(GraphKind::Matcher)).unwrap());
        let matcher = Model::from_bytes(&bytes, "test", &RuntimeOptions::tract(1)).unwrap().into_matcher().unwrap();
        let flat = |v: &[Vec<f32>]| v.concat();
        let out = matcher.match_descriptors([&kp0, &kp1], [&flat(&desc0), &flat(&desc1)], [(64.0, 48.0); 2]).unwrap();
        // Image-1 slot j holds image-0 descriptor order[j]: i ↔ the j with order[j] = i.
        let expected: Vec<i64> = (0..m).map(|i| order.iter().position(|&o| o == i).unwrap() as i64).collect();
        assert_eq!(out.matches.matches0, expected);
        assert!(out.matches.matches1[m..].iter().all(|&j| j == -1), "{:?}", out.matches.matches1);
        config.arm_widths = vec![d];
        let narrow = Weights::init(&config, 1).unwrap();
        let mut params: BTreeMap<String, Param> = narrow.params().map(|(n, p)| (n.to_string(), p.clone())).collect();
        assert!(start.apply(&narrow.layout, d, &mut params).unwrap_err().to_string().contains("arm_widths"));
    }
}
