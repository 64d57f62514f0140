//! Collection runs end to end, as `man pairs`, `man extract`, `man match-pairs`, `man merge` and
//! `man colmap` do them: every output checked against every input first and locked for one
//! writer, the model loaded once, one image or pair per thread, saved as it goes and
//! resumable with the settings that made it.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use super::colmap::{write_database, DatabaseOptions, DatabaseSummary};
use super::features::{Extractor, KeypointFiles};
use super::h5::{H5File, Kind, Settings};
use super::jobs::{self, RunOptions, RunSummary, Shard};
use super::matching::{pair_key, FeatureMatcher};
use super::pairs::{exhaustive, images_of, list_images, read_image_list, read_pairs, sequential, write_pairs};
use crate::error::{Error, Result};
use crate::graph::GraphKind;
use crate::output::{check_outputs, OutputLock};
use crate::pipeline::{KeypointSource, LoadOptions, ModelSource, DEFAULT_WEIGHTS};
use crate::runtime::DescriptorGraph;
use crate::vision::detect::Detector;
use crate::weights::WEIGHTS_FILE;

/// Which images of a collection: the names in a list file, or every image below a folder.
#[derive(Clone, Copy, Debug)]
pub enum ImageNames<'a> {
    /// One name per line, relative to the images folder.
    List(&'a Path),
    /// Every image below this folder, listed recursively.
    Below(&'a Path),
}

impl ImageNames<'_> {
    pub fn read(&self) -> Result<Vec<String>> {
        match self {
            ImageNames::List(file) => read_image_list(file),
            ImageNames::Below(dir) => list_images(dir),
        }
    }

    /// The list file, which no output may replace.
    fn file(&self) -> Option<&Path> {
        match self {
            ImageNames::List(file) => Some(file),
            ImageNames::Below(_) => None,
        }
    }
}

/// Which pairs of a collection's images to match.
#[derive(Clone, Copy, Debug)]
pub enum PairPlan {
    /// Every pair once.
    Exhaustive,
    /// Each image with the next `window`, plus every `loop_closure`-th image after them (0: none).
    Sequential { window: usize, loop_closure: usize },
}

/// Writes the pairs of `plan` over `images` to `out` in hloc's format; returns how many.
pub fn write_pair_list(images: ImageNames, plan: PairPlan, out: &Path) -> Result<usize> {
    let names = images.read()?;
    let mut inputs: Vec<PathBuf> = images.file().map(Path::to_path_buf).into_iter().collect();
    if let ImageNames::Below(dir) = images {
        inputs.extend(names.iter().map(|name| dir.join(name)));
    }
    check_outputs(&inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>(), &[("-o", out)])?;
    let pairs = match plan {
        PairPlan::Exhaustive => exhaustive(&names),
        PairPlan::Sequential { window, loop_closure } => sequential(&names, window, loop_closure)?,
    };
    write_pairs(out, &pairs)?;
    Ok(pairs.len())
}

/// How a collection run goes: the model (each graph on one thread, one image or pair per
/// thread), where keypoints come from, and how the work is spread and saved.
#[derive(Clone, Copy, Debug)]
pub struct CollectionOptions<'a> {
    pub model: LoadOptions<'a>,
    pub detector: Detector,
    /// Keypoints per image from the detector, its strongest.
    pub max_keypoints: usize,
    /// Resize so that the longest side is this many pixels.
    pub resize: Option<usize>,
    /// Worker threads, each on an image or a pair at a time.
    pub jobs: usize,
    /// Only this share of the list.
    pub shard: Shard,
    /// Save the output after this many new results.
    pub save_every: usize,
    /// Extract the turned descriptors too, and match each pair in its best turn.
    pub rotation_search: bool,
}

impl CollectionOptions<'_> {
    /// γ's descriptors graph, single-threaded.
    fn describer(&self) -> Result<DescriptorGraph> {
        self.model.single_threaded().graph(GraphKind::Descriptors)?.into_descriptors()
    }

    /// The features of images below `images`, with this run's detector, resize and limits.
    fn extractor<'b>(
        &'b self,
        describer: &'b DescriptorGraph,
        images: &'b Path,
        keypoint_files: Option<KeypointFiles>,
        half: bool,
    ) -> Result<Extractor<'b>> {
        let detector = KeypointSource::Detector { detector: self.detector, max_keypoints: self.max_keypoints };
        Ok(Extractor {
            describer,
            images,
            keypoints: detector.resolve(&self.model.single_threaded())?,
            keypoint_files,
            resize: self.resize,
            limits: self.model.runtime.limits,
            half,
            rotation_search: self.rotation_search,
        })
    }

    fn run_options(&self) -> RunOptions {
        RunOptions { jobs: self.jobs, save_every: self.save_every }
    }

    /// The files a run reads besides its images, which no output may replace.
    fn inputs<'b>(&self, more: impl IntoIterator<Item = &'b Path>) -> Vec<PathBuf> {
        more.into_iter().map(Path::to_path_buf).chain(self.model.model_files()).collect()
    }

    /// The model's identity: a hash of its weights (or exported graph) file.
    fn model_identity(&self) -> Result<String> {
        let read = |path: &Path| std::fs::read(path).map(Cow::Owned).map_err(|e| Error::io(path, e));
        let bytes = match self.model.source {
            ModelSource::Default => Cow::Borrowed(DEFAULT_WEIGHTS),
            ModelSource::Dir(dir) => read(&dir.join(WEIGHTS_FILE))?,
            ModelSource::Onnx(file) => read(file)?,
        };
        // FNV-1a: the same on every build and platform, as a resume on another machine needs.
        let hash = bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
        Ok(format!("weights {hash:016x}"))
    }

    /// What makes an image's features: the keypoints' source, the resize, the model (its
    /// `model_identity`), the turned descriptors, and the float width stored.
    fn feature_settings(&self, model: &str, keypoint_files: Option<&Path>, half: bool) -> Settings {
        let mut settings = Settings::from([
            ("model".into(), model.into()),
            ("resize".into(), self.resize.map_or("none".into(), |r| r.to_string())),
            ("rotation_search".into(), on_off(self.rotation_search)),
            ("float".into(), if half { "float16" } else { "float32" }.into()),
        ]);
        match keypoint_files {
            Some(dir) => settings.insert("keypoints".into(), format!("files in {}", dir.display())),
            None => {
                settings.insert("max_keypoints".into(), self.max_keypoints.to_string());
                settings.insert("keypoints".into(), self.detector.to_string())
            }
        };
        settings
    }

    /// What makes a pair's matches: the model, its threshold, the rotation search, and the
    /// features matched (their settings, each under `features.`), whose keypoints the
    /// matches index.
    fn match_settings(&self, model: &str, features: Option<&Settings>) -> Settings {
        let mut settings = Settings::from([
            ("model".into(), model.into()),
            ("match_threshold".into(), self.model.match_threshold.map_or("the model's".into(), |t| t.to_string())),
            ("rotation_search".into(), on_off(self.rotation_search)),
        ]);
        settings.extend(features.into_iter().flatten().map(|(k, v)| (format!("{FEATURES}{k}"), v.clone())));
        settings
    }
}

fn on_off(flag: bool) -> String {
    if flag { "on" } else { "off" }.into()
}

/// The prefix of the features' settings among a matches file's.
const FEATURES: &str = "features.";

/// Opens an output to complete: it must hold `kind`, made with `settings`, which it records
/// from now on.
fn open_output(out: &Path, kind: Kind, settings: &Settings) -> Result<H5File> {
    let mut file = H5File::open(out)?;
    file.expect_kind(kind, out, "-o")?;
    file.check_settings(Some(settings), out, "-o", "this run")?;
    file.set_kind(kind);
    file.set_settings(settings);
    Ok(file)
}

/// One extraction: the images, their keypoints, and what is stored.
#[derive(Clone, Copy, Debug)]
pub struct Extraction<'a> {
    /// The images folder; image names are relative to it.
    pub images: &'a Path,
    pub names: ImageNames<'a>,
    /// Per-image keypoint files `DIR/<image name>.{json,csv,npy}` instead of the detector.
    pub keypoint_files: Option<&'a Path>,
    /// Every float dataset in float16, as hloc's `as_half`.
    pub half: bool,
}

/// `man extract`: the features of every image of the shard into hloc's `features.h5` at
/// `out`, completing what `out` already holds.
pub fn extract(extraction: &Extraction, options: &CollectionOptions, out: &Path) -> Result<RunSummary> {
    let inputs = options.inputs(extraction.names.file());
    check_outputs(&inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>(), &[("-o", out)])?;
    let _lock = OutputLock::take(out, "-o")?;
    let names = options.shard.select(&extraction.names.read()?);
    let settings = options.feature_settings(&options.model_identity()?, extraction.keypoint_files, extraction.half);
    let mut file = open_output(out, Kind::Features, &settings)?;
    let describer = options.describer()?;
    let keypoint_files = extraction.keypoint_files.map(|dir| KeypointFiles(dir.to_path_buf()));
    let extractor = options.extractor(&describer, extraction.images, keypoint_files, extraction.half)?;
    jobs::run(&names, String::clone, |n| extractor.extract(n), &mut file, Some(out), options.run_options(), "images")
}

/// Where `match-pairs` takes its features from.
#[derive(Clone, Copy, Debug)]
pub enum FeatureSource<'a> {
    /// A features file from `extract`, made by the same model.
    File(&'a Path),
    /// The images folder: features extracted on the way, not kept.
    Images(&'a Path),
}

/// `man match-pairs`: the matches of every pair of the shard of `pairs` into hloc's
/// `matches.h5` at `out`, completing what `out` already holds.
pub fn match_pairs(
    pairs: &Path,
    features: FeatureSource,
    options: &CollectionOptions,
    out: &Path,
) -> Result<RunSummary> {
    let features_file = match features {
        FeatureSource::File(path) => Some(path),
        FeatureSource::Images(_) => None,
    };
    let inputs = options.inputs([pairs].into_iter().chain(features_file));
    check_outputs(&inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>(), &[("-o", out)])?;
    let _lock = OutputLock::take(out, "-o")?;
    let list = options.shard.select(&read_pairs(pairs)?);
    // The features, and the settings that made them (those of this run for --images).
    let model = options.model_identity()?;
    let (mut stored, origin, feature_settings) = match features {
        FeatureSource::File(path) => {
            let file = H5File::open(path)?;
            file.expect_kind(Kind::Features, path, "--features")?;
            let settings = file.settings(path)?;
            (file, path, settings)
        }
        FeatureSource::Images(dir) => (H5File::default(), dir, Some(options.feature_settings(&model, None, false))),
    };
    let mut file = open_output(out, Kind::Matches, &options.match_settings(&model, feature_settings.as_ref()))?;
    let matcher = options.model.single_threaded().graph(GraphKind::Matcher)?.into_matcher()?;
    if let FeatureSource::Images(dir) = features {
        let describer = options.describer()?;
        let extractor = options.extractor(&describer, dir, None, false)?;
        let names: Vec<String> = images_of(&list).into_iter().map(String::from).collect();
        let extract = |n: &String| extractor.extract(n);
        jobs::run(&names, String::clone, extract, &mut stored, None, options.run_options(), "images")?;
    }
    let pair_matcher =
        FeatureMatcher { matcher: &matcher, features: &stored, origin, rotation_search: options.rotation_search };
    pair_matcher.check(&list)?;
    let key = |(a, b): &(String, String)| pair_key(a, b);
    let work = |(a, b): &(String, String)| pair_matcher.match_pair(a, b);
    jobs::run(&list, key, work, &mut file, Some(out), options.run_options(), "pairs")
}

/// `man merge`: the outputs of several shards in one new file (with `force`, one that replaces
/// an existing file); returns its entry count.
pub fn merge(inputs: &[&Path], out: &Path, force: bool) -> Result<usize> {
    check_outputs(inputs, &[("-o", out)])?;
    let _lock = OutputLock::take(out, "-o")?;
    if out.exists() && !force {
        return Err(Error::output(
            out.display(),
            "-o: exists, and merge writes a new file: name another, or pass --force to replace it",
        ));
    }
    let merged = jobs::merge(inputs)?;
    merged.save(out)?;
    Ok(merged.entries.len())
}

/// The files a COLMAP database is made from.
#[derive(Clone, Copy, Debug)]
pub struct DatabaseInputs<'a> {
    pub features: &'a Path,
    pub matches: &'a Path,
    /// The pairs file the matches were made from.
    pub pairs: &'a Path,
}

/// `man colmap`: a new COLMAP database at `database` from features, matches and pairs.
pub fn colmap_database(inputs: &DatabaseInputs, options: &DatabaseOptions, database: &Path) -> Result<DatabaseSummary> {
    check_outputs(&[inputs.features, inputs.matches, inputs.pairs], &[("--database", database)])?;
    let _lock = OutputLock::take(database, "--database")?;
    let list = read_pairs(inputs.pairs)?;
    let (features, matches) = (H5File::open(inputs.features)?, H5File::open(inputs.matches)?);
    features.expect_kind(Kind::Features, inputs.features, "--features")?;
    matches.expect_kind(Kind::Matches, inputs.matches, "--matches")?;
    // Matches index the keypoints of the features they were made from.
    let made_from: Settings = matches
        .settings(inputs.matches)?
        .unwrap_or_default()
        .into_iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(FEATURES)?.to_string(), v)))
        .collect();
    if !made_from.is_empty() {
        let run = format!("the features {} were made from", inputs.matches.display());
        features.check_settings(Some(&made_from), inputs.features, "--features", &run)?;
    }
    write_database(database, (&features, inputs.features), (&matches, inputs.matches), &list, options)
}
