//! Running an evaluation: every pair through one matcher, then the geometry of design §7.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::baselines::{nn_mutual, nn_ratio, Descriptors};
use super::pairs::{read_pairs, PosePair};
use super::report::{summarize_homography, summarize_pose, table, HomographyResult, PoseResult, Report};
use super::MatcherKind;
use crate::error::{Error, Result};
use crate::geometry::essential::{pose_error, ransac_essential, recover_pose, symmetric_epipolar_distance};
use crate::geometry::homography::{mean_corner_error, ransac_homography, transfer_error, Homography};
use crate::geometry::metrics::EPIPOLAR_THRESHOLD;
use crate::geometry::Mat3;
use crate::graph::GraphKind;
use crate::pipeline::{match_turns, prepare_pair, Given, KeypointSource, LoadOptions, PreparedPair};
use crate::runtime::{DescriptorGraph, Model, PairGraphs};

/// Lowe's ratio for `nn-ratio`.
pub const NN_RATIO: f32 = 0.8;
/// RANSAC settings, after SuperGlue's evaluation (1 px for pose; 3 px for homographies).
const POSE_THRESHOLD_PX: f64 = 1.0;
const HOMOGRAPHY_THRESHOLD_PX: f64 = 3.0;
const RANSAC_CONFIDENCE: f64 = 0.99999;
const RANSAC_ITERATIONS: usize = 10_000;
const RANSAC_SEED: u64 = 0;

/// One matcher, ready to run on pairs of image files: a model's (MAN, or nearest neighbours
/// on its descriptors), or another matcher's results read from files.
pub struct PairMatcher {
    /// The matcher's row name in tables and reports.
    pub name: String,
    matching: Matching,
}

enum Matching {
    Model {
        model: Box<ModelMatcher>,
        keypoints: KeypointSource<'static>,
        /// Instead of `keypoints`, each pair's keypoints from its match file in this folder.
        keypoints_from: Option<PathBuf>,
        resize: Option<usize>,
        /// MAN also on image 1 turned by 90°, 180° and 270° (`pipeline::match_turns`).
        rotation_search: bool,
    },
    /// Per-pair `.npz` files in SuperGlue's format (keypoints0, keypoints1, matches,
    /// match_confidence) in this folder: `{stem0}_{stem1}_matches.npz`, in a subfolder named
    /// after the sequence for homography sequences.
    Files(PathBuf),
}

/// MAN's graphs as `man match` runs them, or nearest neighbours on the descriptors of the
/// model's γ.
#[allow(clippy::large_enum_variant)] // one per evaluation, boxed in `Matching`
enum ModelMatcher {
    Man(PairGraphs),
    Nn(MatcherKind, DescriptorGraph),
}

/// Matches of one pair in original pixels, and the time the matcher took.
pub struct PairMatches {
    pub keypoints: [Vec<[f32; 2]>; 2],
    /// (W, H) of image 0.
    pub size0: (usize, usize),
    pub matches: Vec<(usize, usize)>,
    pub ms: f64,
}

impl PairMatcher {
    /// A model's matcher (`kind`: MAN, or nearest neighbours on its γ's descriptors) on the
    /// keypoints of `keypoints`, each image resized to `resize`.
    pub fn new(
        kind: MatcherKind,
        model: &LoadOptions,
        keypoints: KeypointSource<'static>,
        resize: Option<usize>,
    ) -> Result<Self> {
        let keypoints = keypoints.resolve(model)?;
        let model = match kind {
            MatcherKind::Man => ModelMatcher::Man(model.pair_graphs()?),
            nn => ModelMatcher::Nn(nn, model.graph(GraphKind::Descriptors)?.into_descriptors()?),
        };
        let matching =
            Matching::Model { model: Box::new(model), keypoints, keypoints_from: None, resize, rotation_search: false };
        Ok(Self { name: kind.to_string(), matching })
    }

    /// The same matcher with the rotation search on or off (MAN only; the nearest-neighbour
    /// baselines match as they are).
    pub fn with_rotation_search(mut self, on: bool) -> Self {
        if let Matching::Model { rotation_search, .. } = &mut self.matching {
            *rotation_search = on;
        }
        self
    }

    /// The same matcher on every pair's keypoints from its match file in `dir` (in SuperGlue's
    /// format, as `from_files` reads them), e.g. SIFT's from model/baselines/opencv_sift.py.
    pub fn with_keypoints_from(mut self, dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::data(dir.display(), "not a folder of per-pair .npz match files"));
        }
        if let Matching::Model { keypoints_from, .. } = &mut self.matching {
            *keypoints_from = Some(dir.to_path_buf());
        }
        Ok(self)
    }

    /// Another matcher's results, read from the `.npz` files in `dir`.
    pub fn from_files(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::data(dir.display(), "not a folder of per-pair .npz match files"));
        }
        let name = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
        Ok(Self { name, matching: Matching::Files(dir.to_path_buf()) })
    }

    /// Matches one pair; `key` names its match file (`{stem0}_{stem1}`, with the sequence's
    /// folder in front for sequences).
    pub fn match_pair(&self, images: [&Path; 2], key: &str) -> Result<PairMatches> {
        let match_file = |dir: &Path| dir.join(format!("{key}_matches.npz"));
        let (model, keypoints, keypoints_from, resize, rotation_search) = match &self.matching {
            Matching::Files(dir) => return read_matches(&match_file(dir), images[0]),
            Matching::Model { model, keypoints, keypoints_from, resize, rotation_search } => {
                (model.as_ref(), keypoints, keypoints_from, *resize, *rotation_search)
            }
        };
        let points = match keypoints_from {
            Some(dir) => {
                let path = match_file(dir);
                Some(read_npz_keypoints(&mut open_npz(&path)?, &path)?)
            }
            None => None,
        };
        let given = points.as_ref().map(|[p0, p1]| KeypointSource::Given([Given::Points(p0), Given::Points(p1)]));
        let keypoints = given.as_ref().unwrap_or(keypoints);
        let graph: &Model = match model {
            ModelMatcher::Man(graphs) => graphs.model(),
            ModelMatcher::Nn(_, describer) => describer,
        };
        let prepared = prepare_pair(images, graph.layout.backbone.input_channels(), keypoints, resize, &graph.limits)?;
        let start = Instant::now();
        let [i0, i1] = [&prepared.resized[0].image, &prepared.resized[1].image];
        let kp = &prepared.model_keypoints;
        let matches = match model {
            ModelMatcher::Man(graphs) => {
                match_turns(graphs, [i0, i1], [&kp[0], &kp[1]], rotation_search)?.0.matches.pairs()
            }
            ModelMatcher::Nn(kind, describer) => {
                let d = describer.config.descriptor_dim;
                let (d0, d1) = (describer.describe(i0, &kp[0])?, describer.describe(i1, &kp[1])?);
                let (a, b) = (Descriptors { values: &d0, dim: d }, Descriptors { values: &d1, dim: d });
                let pairs = if *kind == MatcherKind::NnMutual { nn_mutual(&a, &b) } else { nn_ratio(&a, &b, NN_RATIO) };
                pairs.into_iter().map(|(i, j)| (i, j, 1.0)).collect()
            }
        };
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let PreparedPair { originals, keypoints, .. } = prepared;
        Ok(PairMatches {
            keypoints,
            size0: (originals[0].width, originals[0].height),
            matches: matches.into_iter().map(|(i, j, _)| (i, j)).collect(),
            ms,
        })
    }
}

/// A match file in SuperGlue's format: keypoints0 [M, 2], keypoints1 [N, 2] (f32 or f64, in
/// original pixels), matches [M] (index into keypoints1 or −1, any integer type).
type Npz = ndarray_npy::NpzReader<std::fs::File>;

fn open_npz(path: &Path) -> Result<Npz> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    Npz::new(file).map_err(|e| Error::data(path.display(), "not an npz file").caused_by(e))
}

/// `keypoints0` and `keypoints1` [K, 2] (f32 or f64) of a SuperGlue match file.
fn read_npz_keypoints(npz: &mut Npz, path: &Path) -> Result<[Vec<[f32; 2]>; 2]> {
    let bad = |message: String| Error::data(path.display(), message);
    let mut points = |name: &str| -> Result<Vec<[f32; 2]>> {
        let array: ndarray::Array2<f64> = match npz.by_name::<ndarray::OwnedRepr<f32>, ndarray::Ix2>(name) {
            Ok(a) => a.mapv(f64::from),
            Err(_) => npz.by_name(name).map_err(|e| bad(format!("no float [K, 2] `{name}`")).caused_by(e))?,
        };
        if array.ncols() != 2 {
            return Err(bad(format!("`{name}` is {:?}, not [K, 2]", array.shape())));
        }
        let points: Vec<[f32; 2]> = array.rows().into_iter().map(|r| [r[0] as f32, r[1] as f32]).collect();
        crate::image::validate_keypoints(&points, &format!("{}: {name}", path.display()))?;
        Ok(points)
    };
    Ok([points("keypoints0")?, points("keypoints1")?])
}

fn read_matches(path: &Path, image0: &Path) -> Result<PairMatches> {
    let bad = |message: String| Error::data(path.display(), message);
    let mut npz = open_npz(path)?;
    let keypoints = read_npz_keypoints(&mut npz, path)?;
    let matches: Vec<i64> = match npz.by_name::<ndarray::OwnedRepr<i64>, ndarray::Ix1>("matches") {
        Ok(a) => a.to_vec(),
        Err(_) => npz
            .by_name::<ndarray::OwnedRepr<i32>, ndarray::Ix1>("matches")
            .map_err(|e| bad("no integer [M] `matches`".into()).caused_by(e))?
            .iter()
            .map(|&v| v as i64)
            .collect(),
    };
    if matches.len() != keypoints[0].len() {
        return Err(bad(format!("{} matches for {} keypoints0", matches.len(), keypoints[0].len())));
    }
    let n = keypoints[1].len() as i64;
    if let Some(bad_index) = matches.iter().find(|&&j| j < -1 || j >= n) {
        return Err(bad(format!("match index {bad_index} outside the {n} keypoints1")));
    }
    let pairs = matches.iter().enumerate().filter(|(_, &j)| j >= 0).map(|(i, &j)| (i, j as usize)).collect();
    let reader = image::ImageReader::open(image0).map_err(|e| Error::io(image0, e))?;
    let (w, h) = reader
        .with_guessed_format()
        .map_err(|e| Error::io(image0, e))?
        .into_dimensions()
        .map_err(|e| Error::image(image0.display(), "cannot read its size").caused_by(e))?;
    Ok(PairMatches { keypoints, size0: (w as usize, h as usize), matches: pairs, ms: 0.0 })
}

/// `{stem0}_{stem1}`, SuperGlue's name for a pair's match file.
fn pair_key(image0: &Path, image1: &Path) -> String {
    let stem = |p: &Path| p.file_stem().map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    format!("{}_{}", stem(image0), stem(image1))
}

fn progress(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ({eta})").expect("valid template"),
    );
    bar.set_prefix(what.to_string());
    bar
}

fn normalise(k: &Mat3, p: [f32; 2]) -> [f64; 2] {
    // K is upper triangular with k[2][2] = 1 (pinhole intrinsics).
    let y = (p[1] as f64 - k[1][2]) / k[1][1];
    [(p[0] as f64 - k[0][2] - k[0][1] * y) / k[0][0], y]
}

fn essential_from_pose(r: &Mat3, t: &[f64; 3]) -> Mat3 {
    let tx = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]];
    let mut e = [[0.0; 3]; 3];
    for (i, row) in e.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| tx[i][k] * r[k][j]).sum();
        }
    }
    e
}

/// What an evaluation scores: relative pose on a pairs file, or homographies on sequences.
pub enum Benchmark<'a> {
    Pose { pairs: Vec<PosePair>, images: &'a Path },
    Homography { sequences: &'a [PathBuf] },
}

impl<'a> Benchmark<'a> {
    /// The first `max_pairs` pairs of a SuperGlue pairs file, images relative to `images`.
    pub fn pose(pairs_file: &Path, images: &'a Path, max_pairs: Option<usize>) -> Result<Self> {
        let mut pairs = read_pairs(pairs_file)?;
        pairs.truncate(max_pairs.unwrap_or(usize::MAX));
        if pairs.is_empty() {
            return Err(Error::data(pairs_file.display(), "no pairs to evaluate (an empty file, or --max-pairs 0)"));
        }
        Ok(Benchmark::Pose { pairs, images })
    }

    fn is_homography(&self) -> bool {
        matches!(self, Benchmark::Homography { .. })
    }

    /// Scores one matcher into `report`.
    fn score(&self, matcher: &PairMatcher, report: &mut Report) -> Result<()> {
        match self {
            Benchmark::Pose { pairs, images } => {
                let results = evaluate_pose(matcher, pairs, images)?;
                report.add(summarize_pose(&matcher.name, &results), &results);
            }
            Benchmark::Homography { sequences } => {
                let results = evaluate_homography(matcher, sequences)?;
                report.add(summarize_homography(&matcher.name, &results), &results);
            }
        }
        Ok(())
    }
}

/// The matchers an evaluation compares, each a row of its table.
pub struct Evaluation<'a> {
    /// The model's matchers.
    pub matchers: &'a [MatcherKind],
    pub model: LoadOptions<'a>,
    /// A detector's keypoints, unless `keypoints_from` gives each pair's.
    pub keypoints: KeypointSource<'static>,
    /// Each pair's keypoints from its match file in this folder instead (e.g. SIFT's).
    pub keypoints_from: Option<&'a Path>,
    pub resize: Option<usize>,
    /// Other matchers' results: folders of per-pair `.npz` files.
    pub match_files: &'a [PathBuf],
    /// MAN also on image 1 turned by 90°, 180° and 270°.
    pub rotation_search: bool,
}

impl Evaluation<'_> {
    /// Every matcher on `benchmark`; the report's table is `table(&report.summaries, …)`.
    pub fn run(&self, benchmark: &Benchmark) -> Result<Report> {
        let mut report = Report::default();
        for &kind in self.matchers {
            let mut matcher = PairMatcher::new(kind, &self.model, self.keypoints.clone(), self.resize)?
                .with_rotation_search(self.rotation_search);
            if let Some(dir) = self.keypoints_from {
                matcher = matcher.with_keypoints_from(dir)?;
            }
            benchmark.score(&matcher, &mut report)?;
        }
        for dir in self.match_files {
            benchmark.score(&PairMatcher::from_files(dir)?, &mut report)?;
        }
        Ok(report)
    }

    /// `run`, printed as a table (and written as JSON to `out`).
    pub fn run_and_print(&self, benchmark: &Benchmark, out: Option<&Path>) -> Result<()> {
        let report = self.run(benchmark)?;
        print!("{}", table(&report.summaries, benchmark.is_homography()));
        match out {
            Some(path) => report.write(path),
            None => Ok(()),
        }
    }
}

/// Relative pose on pairs with ground truth (design §7).
pub fn evaluate_pose(matcher: &PairMatcher, pairs: &[PosePair], images: &Path) -> Result<Vec<PoseResult>> {
    let bar = progress(pairs.len(), "pose");
    let mut results = Vec::new();
    for pair in pairs {
        let paths = [images.join(&pair.name0), images.join(&pair.name1)];
        let found = matcher.match_pair([&paths[0], &paths[1]], &pair_key(&paths[0], &paths[1]))?;
        let kp = &found.keypoints;
        let p0: Vec<[f64; 2]> = found.matches.iter().map(|&(i, _)| normalise(&pair.k0, kp[0][i])).collect();
        let p1: Vec<[f64; 2]> = found.matches.iter().map(|&(_, j)| normalise(&pair.k1, kp[1][j])).collect();
        let e_gt = essential_from_pose(&pair.r, &pair.t);
        let correct =
            p0.iter().zip(&p1).filter(|(a, b)| symmetric_epipolar_distance(&e_gt, a, b) < EPIPOLAR_THRESHOLD).count();
        let focal = (pair.k0[0][0] + pair.k0[1][1] + pair.k1[0][0] + pair.k1[1][1]) / 4.0;
        let error =
            ransac_essential(&p0, &p1, POSE_THRESHOLD_PX / focal, RANSAC_CONFIDENCE, RANSAC_ITERATIONS, RANSAC_SEED)
                .and_then(|est| recover_pose(&est.e, &p0, &p1, Some(&est.inliers)))
                .map(|(r, t, _)| pose_error(&r, &t, &pair.r, &pair.t))
                .unwrap_or(f64::INFINITY);
        results.push(PoseResult {
            pair: format!("{} {}", pair.name0, pair.name1),
            keypoints: [kp[0].len(), kp[1].len()],
            matches: found.matches.len(),
            correct,
            pose_error_deg: error,
            ms: found.ms,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(results)
}

/// An Oxford/HPatches-style sequence: img1 … imgK (any extension) and H1to2p … H1toKp.
pub fn sequence_pairs(dir: &Path) -> Result<Vec<(PathBuf, PathBuf, PathBuf)>> {
    let find_image = |k: usize| -> Option<PathBuf> {
        ["png", "ppm", "jpg", "pgm"].iter().map(|ext| dir.join(format!("img{k}.{ext}"))).find(|p| p.exists())
    };
    if !dir.is_dir() {
        return Err(Error::data(dir.display(), "no such folder (a sequence is a folder of img1…imgK and H1toKp)"));
    }
    let first = find_image(1).ok_or_else(|| Error::data(dir.display(), "no img1.* in the folder"))?;
    let mut pairs = Vec::new();
    for k in 2.. {
        let h = dir.join(format!("H1to{k}p"));
        let Some(image) = find_image(k) else {
            // The sequence ends at the first missing image; a homography or image beyond it
            // means a file is missing, not that the sequence is over.
            if h.exists() || find_image(k + 1).is_some() {
                return Err(Error::data(dir.display(), format!("img{k}.* is missing")));
            }
            break;
        };
        if !h.exists() {
            return Err(Error::data(dir.display(), format!("img{k} has no H1to{k}p")));
        }
        pairs.push((first.clone(), image, h));
    }
    if pairs.is_empty() {
        return Err(Error::data(dir.display(), "no img2.* with H1to2p"));
    }
    Ok(pairs)
}

/// Homography estimation on sequences (design §7): mean corner error of the estimate.
pub fn evaluate_homography(matcher: &PairMatcher, dirs: &[PathBuf]) -> Result<Vec<HomographyResult>> {
    let mut pairs = Vec::new();
    for dir in dirs {
        let sequence = dir.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        pairs.extend(sequence_pairs(dir)?.into_iter().map(|p| (sequence.clone(), p)));
    }
    let bar = progress(pairs.len(), "homography");
    let mut results = Vec::new();
    for (sequence, (image0, image1, h_path)) in &pairs {
        let h_gt = Homography::read(h_path)?;
        let found = matcher.match_pair([image0, image1], &format!("{sequence}/{}", pair_key(image0, image1)))?;
        let kp = &found.keypoints;
        let to_f64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        let p0: Vec<[f64; 2]> = found.matches.iter().map(|&(i, _)| to_f64(kp[0][i])).collect();
        let p1: Vec<[f64; 2]> = found.matches.iter().map(|&(_, j)| to_f64(kp[1][j])).collect();
        let correct =
            p0.iter().zip(&p1).filter(|(a, b)| transfer_error(&h_gt.0, a, b) < HOMOGRAPHY_THRESHOLD_PX).count();
        let (w, h) = (found.size0.0 as f64, found.size0.1 as f64);
        let error =
            ransac_homography(&p0, &p1, HOMOGRAPHY_THRESHOLD_PX, RANSAC_CONFIDENCE, RANSAC_ITERATIONS, RANSAC_SEED)
                .map(|est| mean_corner_error(&est.h, &h_gt.0, w, h))
                .unwrap_or(f64::INFINITY);
        results.push(HomographyResult {
            pair: format!("{} {}", image0.display(), image1.display()),
            keypoints: [kp[0].len(), kp[1].len()],
            matches: found.matches.len(),
            correct,
            corner_error_px: error,
            ms: found.ms,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_npz(path: &Path, matches: &[i64]) {
        let mut npz = ndarray_npy::NpzWriter::new(std::fs::File::create(path).unwrap());
        let k0 = ndarray::arr2(&[[1.0f32, 2.0], [3.0, 4.0], [5.0, 6.0]]);
        let k1 = ndarray::arr2(&[[7.0f64, 8.0], [9.0, 10.0]]);
        npz.add_array("keypoints0", &k0).unwrap();
        npz.add_array("keypoints1", &k1).unwrap();
        npz.add_array("matches", &ndarray::arr1(matches)).unwrap();
        npz.finish().unwrap();
    }

    #[test]
    fn match_files_in_superglue_format_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let image = dir.path().join("a.png");
        image::GrayImage::new(12, 9).save(&image).unwrap();
        let file = dir.path().join("a_b_matches.npz");
        write_npz(&file, &[1, -1, 0]);
        let found = read_matches(&file, &image).unwrap();
        assert_eq!(found.matches, vec![(0, 1), (2, 0)]);
        assert_eq!((found.keypoints[1][1], found.size0), ([9.0, 10.0], (12, 9)));
        write_npz(&file, &[2, -1, 0]);
        let e = crate::error::report(&read_matches(&file, &image).err().unwrap());
        assert!(e.contains("a_b_matches.npz") && e.contains("match index 2 outside the 2 keypoints1"), "{e}");
        write_npz(&file, &[0, 1]);
        let e = crate::error::report(&read_matches(&file, &image).err().unwrap());
        assert!(e.contains("2 matches for 3 keypoints0"), "{e}");
    }
}
