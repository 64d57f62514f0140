//! The main job: two image files in, correspondences out. Loads and resizes the images,
//! detects or reads keypoints, runs the model, and reports everything in original pixels.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::choice::Choice;
use crate::config::BackboneKind;
use crate::error::{Error, Result};
use crate::geometry::essential::consistent_matches;
use crate::geometry::homography::Homography;
use crate::graph::{build_graph, encode, ExportOptions, GraphKind};
use crate::image::{Image, MIN_SIDE};
use crate::limits::Limits;
use crate::output::{check_outputs, write_atomic};
use crate::runtime::{BackboneGraph, GraphOutputs, Model, PairGraphs, RuntimeKind, RuntimeOptions};
use crate::vision::detect::{detect, score_map_keypoints, Detector};
use crate::vision::dkd::{dkd_keypoints, DKD_THRESHOLD};
use crate::vision::keypoints::{check_inside, read_keypoints};
use crate::vision::load::{load_image_checked, resize_longest, resized_size, Resized};
use crate::vision::rotation::Turn;
use crate::vision::viz::{check_png_path, render, save_png, Colouring};
use crate::weights::{load_model_dir, Weights, CONFIG_FILE, WEIGHTS_FILE};

/// The model shipped in the binary: `model/man-default/`.
pub const DEFAULT_WEIGHTS: &[u8] = include_bytes!("../model/man-default/weights.safetensors");

/// Where the matching graph comes from.
#[derive(Clone, Copy, Debug)]
pub enum ModelSource<'a> {
    /// The model embedded in the binary.
    Default,
    /// A model directory (config + weights); its graphs are built on the fly.
    Dir(&'a Path),
    /// An exported full graph.
    Onnx(&'a Path),
}

/// What a run loads: where the model comes from, how its graphs run, and the match threshold
/// (the model's when `None`).
#[derive(Clone, Copy, Debug)]
pub struct LoadOptions<'a> {
    pub source: ModelSource<'a>,
    pub runtime: RuntimeOptions,
    pub match_threshold: Option<f32>,
}

impl<'a> LoadOptions<'a> {
    /// `source` in `runtime` with the model's threshold.
    pub fn new(source: ModelSource<'a>, runtime: RuntimeOptions) -> Self {
        Self { source, runtime, match_threshold: None }
    }

    /// The same, with every graph's plans on the calling thread (one image or pair per thread).
    pub fn single_threaded(self) -> Self {
        Self { runtime: self.runtime.with_threads(1), ..self }
    }

    /// The model files these options read (none for the embedded model), so that a run can
    /// check that no output overwrites them.
    pub fn model_files(&self) -> Vec<PathBuf> {
        match self.source {
            ModelSource::Default => Vec::new(),
            ModelSource::Dir(dir) => vec![dir.join(WEIGHTS_FILE), dir.join(CONFIG_FILE)],
            ModelSource::Onnx(file) => vec![file.to_path_buf()],
        }
    }

    /// Loads one graph of the model into its runtime (`man match` uses the descriptors and
    /// matcher graphs, or an exported full graph; the nearest-neighbour baselines the
    /// descriptors). The match threshold applies to the graphs that match.
    pub fn graph(&self, graph: GraphKind) -> Result<Model> {
        let threshold = match graph {
            GraphKind::Full | GraphKind::Matcher | GraphKind::Colmap => self.match_threshold,
            GraphKind::Backbone | GraphKind::Descriptors => None,
        };
        let mut weights = match self.source {
            ModelSource::Onnx(path) if threshold.is_some() => {
                return Err(Error::graph(
                    path.display(),
                    "an exported graph has its match threshold built in; re-export it with \
                     `man export --match-threshold`, or pass the model directory",
                ))
            }
            ModelSource::Onnx(path) => {
                let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
                let model = Model::from_bytes(&bytes, &path.display().to_string(), &self.runtime)?;
                if model.kind != graph {
                    return Err(Error::graph(
                        path.display(),
                        format!(
                            "a {} graph; this needs a {} graph (man export --graph {})",
                            model.kind.name(),
                            graph.name(),
                            graph.name()
                        ),
                    ));
                }
                return Ok(model);
            }
            ModelSource::Dir(dir) => load_model_dir(dir)?,
            ModelSource::Default => Weights::from_safetensors(DEFAULT_WEIGHTS, "the embedded default model")?,
        };
        if let Some(threshold) = threshold {
            weights.set_match_threshold(threshold)?;
        }
        let bytes = encode(&build_graph(&weights, &ExportOptions::new(graph))?);
        Model::from_bytes(&bytes, &format!("the model's {} graph", graph.name()), &self.runtime)
    }

    /// What `man match` runs on a pair: an exported file's full graph; for a model directory
    /// or the default, in tract the descriptors and matcher graphs (`PairGraphs` says why
    /// two), in onnxruntime the full graph, which it plans once for any size and runs faster
    /// than the two.
    pub fn pair_graphs(&self) -> Result<PairGraphs> {
        Ok(match (self.source, self.runtime.runtime) {
            (ModelSource::Default | ModelSource::Dir(_), RuntimeKind::Tract) => PairGraphs::Staged {
                describer: self.graph(GraphKind::Descriptors)?.into_descriptors()?,
                matcher: self.graph(GraphKind::Matcher)?.into_matcher()?,
            },
            _ => PairGraphs::Full(self.graph(GraphKind::Full)?.into_full()?),
        })
    }
}

/// Where keypoints come from.
#[derive(Clone)]
pub enum KeypointSource<'a> {
    /// Each image's keypoints given: keypoint files, or points another detector found (`man
    /// eval --keypoints-from`).
    Given([Given<'a>; 2]),
    Detector {
        detector: Detector,
        max_keypoints: usize,
    },
    /// The score map of the model's own backbone (`alike`, `aliked`), from its backbone
    /// graph: what `Detector::Alike` and `Detector::Aliked` become once `resolve`d.
    ScoreMap {
        backbone: std::sync::Arc<BackboneGraph>,
        max_keypoints: usize,
        /// How keypoints are read off the map: ALIKE's way or ALIKED's DKD.
        detector: Detector,
    },
}

impl KeypointSource<'_> {
    /// Turns `Detector::Alike` and `Detector::Aliked` into the score map of the model's
    /// backbone, which must be of that kind; every other source stays as it is.
    pub fn resolve(self, model: &LoadOptions) -> Result<Self> {
        let KeypointSource::Detector { detector, max_keypoints } = self else { return Ok(self) };
        let needs = match detector {
            Detector::Alike => BackboneKind::Alike,
            Detector::Aliked => BackboneKind::Aliked,
            _ => return Ok(self),
        };
        let backbone = model.graph(GraphKind::Backbone)?.into_backbone()?;
        let kind = backbone.config.backbone.kind;
        if kind != needs {
            return Err(Error::Argument(format!(
                "--detector {detector} reads the score map of an {needs} backbone, and this model's backbone is {kind}"
            )));
        }
        Ok(KeypointSource::ScoreMap { backbone: std::sync::Arc::new(backbone), max_keypoints, detector })
    }
}

/// Keypoints, and the score map's value at each where their source is one.
pub type Detected = (Vec<[f32; 2]>, Option<Vec<f32>>);

impl KeypointSource<'_> {
    /// The keypoints a detector or score map finds in `image`.
    pub fn detect(&self, image: &Image) -> Result<Detected> {
        match self {
            KeypointSource::Given(_) => Err(Error::Argument("given keypoints are read, not detected".into())),
            KeypointSource::Detector { detector, max_keypoints } => {
                Ok((detect(image, *detector, *max_keypoints)?, None))
            }
            KeypointSource::ScoreMap { backbone, max_keypoints, detector } => {
                let score = backbone.dense(image)?.score;
                let score = score.ok_or_else(|| Error::runtime("the backbone graph", "gave no score map"))?;
                let (w, h) = (image.width, image.height);
                if *detector == Detector::Aliked {
                    let found = dkd_keypoints(&score, (w, h), *max_keypoints, Some(DKD_THRESHOLD))?;
                    return Ok(found.iter().map(|k| (k.position, k.score)).unzip()).map(|(p, s)| (p, Some(s)));
                }
                let points = score_map_keypoints(&score, (w, h), *max_keypoints)?;
                let at = |p: &[f32; 2]| score[p[1].round() as usize * w + p[0].round() as usize];
                let values = points.iter().map(at).collect();
                Ok((points, Some(values)))
            }
        }
    }
}

/// Timings of one pair, in milliseconds. The two images are loaded and their keypoints found
/// at the same time, so `load_ms` and `keypoints_ms` are the slower image's.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Timings {
    pub load_ms: f64,
    pub keypoints_ms: f64,
    pub match_ms: f64,
}

/// Everything `man match` reports, in original pixels.
#[derive(Clone, Debug, Serialize)]
pub struct MatchReport {
    pub image0: PathBuf,
    pub image1: PathBuf,
    /// (W, H) of the original images.
    pub size0: [usize; 2],
    pub size1: [usize; 2],
    pub keypoints0: Vec<[f32; 2]>,
    pub keypoints1: Vec<[f32; 2]>,
    /// Matched pairs (i, j): keypoints0[i] ↔ keypoints1[j].
    pub matches: Vec<[usize; 2]>,
    pub scores: Vec<f32>,
    /// Per keypoint of image 0: its match in image 1 or −1 (SuperGlue's `matches`).
    pub matches0: Vec<i64>,
    pub matching_scores0: Vec<f32>,
    /// Degrees image 1 was turned clockwise for the matches (the rotation search's winner; 0
    /// without the search).
    pub rotation: u32,
    pub timings: Timings,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// A pair made ready for a matcher: the images as loaded and as resized, and the keypoints in
/// both pixel grids.
pub struct PreparedPair {
    pub originals: [Image; 2],
    pub resized: [Resized; 2],
    /// Keypoints in original pixels (what reports give).
    pub keypoints: [Vec<[f32; 2]>; 2],
    /// The same keypoints in resized pixels (what the model sees).
    pub model_keypoints: [Vec<[f32; 2]>; 2],
    pub timings: Timings,
}

/// One image made ready: as loaded, as resized, and its keypoints in both pixel grids.
pub struct PreparedImage {
    pub original: Image,
    pub resized: Resized,
    /// Keypoints in original pixels.
    pub keypoints: Vec<[f32; 2]>,
    /// The same keypoints in resized pixels.
    pub model_keypoints: Vec<[f32; 2]>,
    /// The score map's value at each keypoint where the source is one (ALIKE's).
    pub scores: Option<Vec<f32>>,
    /// Milliseconds to load, check and resize, and to get the keypoints.
    pub load_ms: f64,
    pub keypoints_ms: f64,
}

/// An image's keypoints given rather than detected, in original pixels.
#[derive(Clone, Copy)]
pub enum Given<'a> {
    File(&'a Path),
    Points(&'a [[f32; 2]]),
}

/// Loads (in `channels`: 1 gray, 3 RGB), checks and resizes an image; its keypoints are the
/// `given` ones, or come from `keypoints` otherwise.
pub fn prepare_image(
    path: &Path,
    given: Option<Given>,
    channels: usize,
    keypoints: &KeypointSource,
    resize: Option<usize>,
    limits: &Limits,
) -> Result<PreparedImage> {
    let start = Instant::now();
    let name = path.display().to_string();
    let original = load_image_checked(path, channels, |(width, height), bytes| {
        let (w, h) = resized_size(width, height, resize)?;
        if let Some(long_side) = resize.filter(|_| w.min(h) < MIN_SIDE) {
            return Err(Error::image(
                &name,
                format!(
                    "--resize {long_side} makes its {width}x{height} pixels {w}x{h}, smaller than the \
                     {MIN_SIDE}x{MIN_SIDE} the backbone needs (no keypoint is found there); give a larger --resize"
                ),
            ));
        }
        limits.check_image(&name, w, h)?;
        limits.check_decode(&name, (width, height), bytes)
    })?;
    original.validate(&name)?;
    let resized = resize_longest(&original, resize)?;
    let load_ms = ms(start);
    let start = Instant::now();
    let size = (original.width, original.height);
    let (points, scores) = match (given, keypoints) {
        (Some(given), _) => {
            let points = match given {
                Given::File(file) => read_keypoints(file, size)?,
                Given::Points(points) => {
                    check_inside(points, size).map_err(|e| Error::keypoints(&name, e))?;
                    points.to_vec()
                }
            };
            (points.iter().map(|&p| resized.to_resized(p)).collect(), None)
        }
        (None, KeypointSource::Given(_)) => {
            return Err(Error::Argument(format!("{name}: keypoints are given per image, and this one has none")));
        }
        (None, source) => source.detect(&resized.image)?,
    };
    let keypoints = points.iter().map(|&p| resized.to_original(p)).collect();
    Ok(PreparedImage {
        original,
        resized,
        keypoints,
        model_keypoints: points,
        scores,
        load_ms,
        keypoints_ms: ms(start),
    })
}

/// Loads (in `channels`: 1 gray, 3 RGB), checks and resizes two images and gets their
/// keypoints, one image on another thread (the detectors run on one core each).
pub fn prepare_pair(
    images: [&Path; 2],
    channels: usize,
    keypoints: &KeypointSource,
    resize: Option<usize>,
    limits: &Limits,
) -> Result<PreparedPair> {
    let given = match keypoints {
        KeypointSource::Given(given) => given.map(Some),
        _ => [None, None],
    };
    let prepare = |i: usize| prepare_image(images[i], given[i], channels, keypoints, resize, limits);
    let (a, b) = std::thread::scope(|scope| {
        let second = scope.spawn(|| prepare(1));
        (prepare(0), second.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
    });
    let [a, b] = [a?, b?];
    let timings =
        Timings { load_ms: a.load_ms.max(b.load_ms), keypoints_ms: a.keypoints_ms.max(b.keypoints_ms), match_ms: 0.0 };
    Ok(PreparedPair {
        originals: [a.original, b.original],
        resized: [a.resized, b.resized],
        keypoints: [a.keypoints, b.keypoints],
        model_keypoints: [a.model_keypoints, b.model_keypoints],
        timings,
    })
}

/// Pixels within which a match counts as consistent in the rotation search.
const TURN_INLIER_PX: f64 = 4.0;

/// The matches of image 0 with image 1 as given or, with `rotation_search`, also turned by
/// 90°, 180° and 270° (exact pixel turns): the turn whose matches one relative pose explains
/// best wins (`consistent_matches`), the given orientation on a tie. The matches index the
/// keypoints as given either way.
pub fn match_turns(
    graphs: &PairGraphs,
    images: [&Image; 2],
    keypoints: [&[[f32; 2]]; 2],
    rotation_search: bool,
) -> Result<(GraphOutputs, Turn)> {
    if !rotation_search {
        return Ok((graphs.match_images(images, keypoints)?, Turn::NONE));
    }
    let size1 = (images[1].width, images[1].height);
    let turned: Vec<(Image, Vec<[f32; 2]>)> = Turn::ALL
        .iter()
        .map(|turn| (turn.image(images[1]), keypoints[1].iter().map(|&p| turn.point(p, size1)).collect()))
        .collect();
    let outputs = graphs.match_alternatives((images[0], keypoints[0]), &turned)?;
    Ok(best_turn(outputs, keypoints, [(images[0].width, images[0].height), size1]))
}

/// Of the matches of image 0 with image 1 in each turn of `Turn::ALL` (indexing the keypoints
/// as given, in images of `sizes`), those one relative pose explains best; the first on a tie.
pub fn best_turn(
    outputs: Vec<GraphOutputs>,
    keypoints: [&[[f32; 2]]; 2],
    sizes: [(usize, usize); 2],
) -> (GraphOutputs, Turn) {
    let consistent = |out: &GraphOutputs| {
        let (p0, p1): (Vec<_>, Vec<_>) =
            out.matches.pairs().iter().map(|&(i, j, _)| (keypoints[0][i], keypoints[1][j])).unzip();
        consistent_matches(&p0, &p1, sizes, TURN_INLIER_PX)
    };
    let counts: Vec<usize> = outputs.iter().map(consistent).collect();
    let best = (0..counts.len()).fold(0, |best, k| if counts[k] > counts[best] { k } else { best });
    let out = outputs.into_iter().nth(best).expect("one output per turn");
    (out, Turn::ALL[best])
}

/// Matches two image files, with the rotation search when asked (`match_turns`). Returns the
/// report and the original images (for drawing).
pub fn match_files(
    model: &PairGraphs,
    images: [&Path; 2],
    keypoints: &KeypointSource,
    resize: Option<usize>,
    rotation_search: bool,
) -> Result<(MatchReport, [Image; 2])> {
    let reference = model.model();
    let pair = prepare_pair(images, reference.layout.backbone.input_channels(), keypoints, resize, &reference.limits)?;
    let start = Instant::now();
    let model_kp = &pair.model_keypoints;
    let resized = [&pair.resized[0].image, &pair.resized[1].image];
    let (out, turn) = match_turns(model, resized, [&model_kp[0], &model_kp[1]], rotation_search)?;
    let timings = Timings { match_ms: ms(start), ..pair.timings };

    let pairs = out.matches.pairs();
    let [kp0, kp1] = pair.keypoints;
    let report = MatchReport {
        image0: images[0].to_path_buf(),
        image1: images[1].to_path_buf(),
        size0: [pair.originals[0].width, pair.originals[0].height],
        size1: [pair.originals[1].width, pair.originals[1].height],
        keypoints0: kp0,
        keypoints1: kp1,
        matches: pairs.iter().map(|&(i, j, _)| [i, j]).collect(),
        scores: pairs.iter().map(|&(_, _, s)| s).collect(),
        matches0: out.matches.matches0,
        matching_scores0: out.matches.scores0,
        rotation: turn.degrees(),
        timings,
    };
    Ok((report, pair.originals))
}

/// Pixels within which a match counts as correct under a ground-truth homography.
pub const CORRECT_PX: f64 = 3.0;

/// One `man match` run: two images, where their keypoints come from, and what to write.
pub struct MatchJob<'a> {
    pub images: [&'a Path; 2],
    /// Where the keypoints come from: files (`KeypointSource::Given`) or a detector.
    pub keypoints: KeypointSource<'a>,
    /// Resize so that the longest side is this many pixels.
    pub resize: Option<usize>,
    /// A ground-truth homography (3×3 text) from image 0 to image 1: counts the correct matches
    /// and colours the drawing by them.
    pub homography: Option<&'a Path>,
    /// The report: `.json`, or SuperGlue's `.npz`.
    pub out: Option<&'a Path>,
    /// The matches drawn side by side, a `.png`.
    pub viz: Option<&'a Path>,
    /// Also match image 1 turned by 90°, 180° and 270°, and keep the best turn.
    pub rotation_search: bool,
}

/// What a `man match` run found.
pub struct MatchOutcome {
    pub report: MatchReport,
    /// Matches within `CORRECT_PX` of the ground truth, with a homography.
    pub correct: Option<usize>,
}

impl MatchJob<'_> {
    /// Checks every output before the work (none may destroy an input or another output),
    /// matches the pair, and writes the report and the drawing.
    pub fn run(&self, model: &LoadOptions) -> Result<MatchOutcome> {
        let model_files = model.model_files();
        let mut inputs: Vec<&Path> = self.images.to_vec();
        if let KeypointSource::Given(given) = &self.keypoints {
            inputs.extend(given.iter().filter_map(|g| match g {
                Given::File(path) => Some(*path),
                Given::Points(_) => None,
            }));
        }
        inputs.extend(self.homography);
        inputs.extend(model_files.iter().map(PathBuf::as_path));
        let outputs: Vec<(&str, &Path)> =
            [("-o", self.out), ("--viz", self.viz)].into_iter().filter_map(|(flag, p)| Some((flag, p?))).collect();
        check_outputs(&inputs, &outputs)?;
        if let Some(out) = self.out {
            MatchReport::is_npz(out)?;
        }
        if let Some(viz) = self.viz {
            check_png_path(viz)?;
        }
        let homography = self.homography.map(Homography::read).transpose()?;
        let graphs = model.pair_graphs()?;
        let keypoints = self.keypoints.clone().resolve(model)?;
        let (report, images) = match_files(&graphs, self.images, &keypoints, self.resize, self.rotation_search)?;
        let pairs: Vec<([f32; 2], [f32; 2])> =
            report.matches.iter().map(|&[i, j]| (report.keypoints0[i], report.keypoints1[j])).collect();
        let correct = homography.map(|h| h.correct(&pairs, CORRECT_PX));
        if let Some(out) = self.out {
            report.write(out)?;
        }
        if let Some(path) = self.viz {
            let matches: Vec<(usize, usize)> = report.matches.iter().map(|&[i, j]| (i, j)).collect();
            let colouring = match &correct {
                Some(c) => Colouring::Correctness(c),
                None => Colouring::Confidence(&report.scores),
            };
            let kp = [report.keypoints0.as_slice(), report.keypoints1.as_slice()];
            save_png(&render([&images[0], &images[1]], kp, &matches, colouring), path)?;
        }
        let correct = correct.map(|c| c.iter().filter(|&&ok| ok).count());
        Ok(MatchOutcome { report, correct })
    }
}

impl MatchReport {
    /// Writes JSON, or SuperGlue's `.npz` (keypoints0, keypoints1, matches, match_confidence)
    /// when the path ends in `.npz`. Atomic either way.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = if Self::is_npz(path)? { self.to_npz()? } else { self.to_json().into_bytes() };
        write_atomic(path, &bytes)
    }

    /// Whether a report path asks for `.npz` (else `.json`); any other extension is refused,
    /// so that a typo never writes JSON under a misleading name.
    pub fn is_npz(path: &Path) -> Result<bool> {
        match crate::output::extension(path).as_deref() {
            Some("npz") => Ok(true),
            Some("json") => Ok(false),
            _ => Err(Error::output(path.display(), "a match report is written as .json or .npz: name it so")),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a report always serialises")
    }

    fn to_npz(&self) -> Result<Vec<u8>> {
        let points = |kp: &[[f32; 2]]| {
            ndarray::Array2::from_shape_vec((kp.len(), 2), kp.iter().flatten().copied().collect()).expect("K×2")
        };
        let fail =
            |e: ndarray_npy::WriteNpzError| Error::output("the match report", "cannot encode the npz").caused_by(e);
        let mut npz = ndarray_npy::NpzWriter::new(std::io::Cursor::new(Vec::new()));
        npz.add_array("keypoints0", &points(&self.keypoints0)).map_err(fail)?;
        npz.add_array("keypoints1", &points(&self.keypoints1)).map_err(fail)?;
        npz.add_array("matches", &ndarray::Array1::from(self.matches0.clone())).map_err(fail)?;
        npz.add_array("match_confidence", &ndarray::Array1::from(self.matching_scores0.clone())).map_err(fail)?;
        Ok(npz.finish().map_err(fail)?.into_inner())
    }
}
