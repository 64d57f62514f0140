//! Running an evaluation: every pair through one matcher, then the geometry of SPEC §7.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::baselines::{nn_mutual, nn_ratio, Descriptors};
use super::pairs::PosePair;
use super::report::{HomographyResult, PoseResult};
use super::MatcherKind;
use crate::error::{Error, Result};
use crate::geometry::essential::{pose_error, ransac_essential, recover_pose, symmetric_epipolar_distance};
use crate::geometry::homography::{mean_corner_error, ransac_homography, transfer_error, Homography};
use crate::geometry::metrics::EPIPOLAR_THRESHOLD;
use crate::geometry::Mat3;
use crate::graph::GraphKind;
use crate::pipeline::{load_model, prepare_pair, KeypointSource, ModelSource, PreparedPair};
use crate::runtime::{Model, RuntimeKind};

/// Lowe's ratio for `nn-ratio`.
pub const NN_RATIO: f32 = 0.8;
/// RANSAC settings, after SuperGlue's evaluation (1 px for pose; 3 px for homographies).
const POSE_THRESHOLD_PX: f64 = 1.0;
const HOMOGRAPHY_THRESHOLD_PX: f64 = 3.0;
const RANSAC_CONFIDENCE: f64 = 0.99999;
const RANSAC_ITERATIONS: usize = 10_000;
const RANSAC_SEED: u64 = 0;

/// One matcher, ready to run on pairs of image files.
pub struct PairMatcher {
    pub kind: MatcherKind,
    model: Model,
    keypoints: KeypointSource<'static>,
    resize: Option<usize>,
}

/// Matches of one pair in original pixels, and the time the matcher took.
pub struct PairMatches {
    pub prepared: PreparedPair,
    pub matches: Vec<(usize, usize)>,
    pub ms: f64,
}

impl PairMatcher {
    pub fn new(
        kind: MatcherKind,
        source: ModelSource,
        runtime: RuntimeKind,
        threads: usize,
        keypoints: KeypointSource<'static>,
        resize: Option<usize>,
        threshold: Option<f32>,
    ) -> Result<Self> {
        let graph = if kind == MatcherKind::Man { GraphKind::Full } else { GraphKind::Backbone };
        let keypoints = keypoints.resolve(&source, runtime, threads)?;
        Ok(Self { kind, model: load_model(source, graph, runtime, threads, threshold)?, keypoints, resize })
    }

    pub fn match_pair(&self, images: [&Path; 2]) -> Result<PairMatches> {
        let prepared = prepare_pair(images, self.model.layout.backbone.input_channels(), &self.keypoints, self.resize)?;
        let start = Instant::now();
        let [i0, i1] = [&prepared.resized[0].image, &prepared.resized[1].image];
        let kp = &prepared.model_keypoints;
        let matches = match self.kind {
            MatcherKind::Man => self.model.match_images([i0, i1], [&kp[0], &kp[1]])?.matches.pairs(),
            MatcherKind::NnMutual | MatcherKind::NnRatio => {
                let d = self.model.config.descriptor_dim;
                let (d0, d1) = (self.model.describe(i0, &kp[0])?, self.model.describe(i1, &kp[1])?);
                let (a, b) = (Descriptors { values: &d0, dim: d }, Descriptors { values: &d1, dim: d });
                let pairs =
                    if self.kind == MatcherKind::NnMutual { nn_mutual(&a, &b) } else { nn_ratio(&a, &b, NN_RATIO) };
                pairs.into_iter().map(|(i, j)| (i, j, 1.0)).collect()
            }
        };
        let ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(PairMatches { prepared, matches: matches.into_iter().map(|(i, j, _)| (i, j)).collect(), ms })
    }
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

/// Relative pose on pairs with ground truth (SPEC §7).
pub fn evaluate_pose(matcher: &PairMatcher, pairs: &[PosePair], images: &Path) -> Result<Vec<PoseResult>> {
    let bar = progress(pairs.len(), "pose");
    let mut results = Vec::new();
    for pair in pairs {
        let paths = [images.join(&pair.name0), images.join(&pair.name1)];
        let found = matcher.match_pair([&paths[0], &paths[1]])?;
        let kp = &found.prepared.keypoints;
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
    let first = find_image(1).ok_or_else(|| Error::data("", format!("{}: no img1.* in the folder", dir.display())))?;
    let mut pairs = Vec::new();
    for k in 2.. {
        let (Some(image), h) = (find_image(k), dir.join(format!("H1to{k}p"))) else { break };
        if !h.exists() {
            return Err(Error::data("", format!("{}: img{k} has no H1to{k}p", dir.display())));
        }
        pairs.push((first.clone(), image, h));
    }
    if pairs.is_empty() {
        return Err(Error::data("", format!("{}: no img2.* with H1to2p", dir.display())));
    }
    Ok(pairs)
}

/// Homography estimation on sequences (SPEC §7): mean corner error of the estimate.
pub fn evaluate_homography(matcher: &PairMatcher, dirs: &[PathBuf]) -> Result<Vec<HomographyResult>> {
    let mut pairs = Vec::new();
    for dir in dirs {
        pairs.extend(sequence_pairs(dir)?);
    }
    let bar = progress(pairs.len(), "homography");
    let mut results = Vec::new();
    for (image0, image1, h_path) in &pairs {
        let h_gt = Homography::read(h_path)?;
        let found = matcher.match_pair([image0, image1])?;
        let kp = &found.prepared.keypoints;
        let to_f64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        let p0: Vec<[f64; 2]> = found.matches.iter().map(|&(i, _)| to_f64(kp[0][i])).collect();
        let p1: Vec<[f64; 2]> = found.matches.iter().map(|&(_, j)| to_f64(kp[1][j])).collect();
        let correct =
            p0.iter().zip(&p1).filter(|(a, b)| transfer_error(&h_gt.0, a, b) < HOMOGRAPHY_THRESHOLD_PX).count();
        let (w, h) = (found.prepared.originals[0].width as f64, found.prepared.originals[0].height as f64);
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
