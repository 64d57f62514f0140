//! The `man` command line: clap's definitions of the commands, and a dispatch of each to the
//! library function that does its work.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};
use serde::Serialize;

use man::choice::Choice;
use man::config::PRESETS;
use man::eval::run::{Benchmark, Evaluation};
use man::eval::MatcherKind;
use man::graph::builder::DEFAULT_OPSET;
use man::graph::sinkhorn::SinkhornForm;
use man::graph::{export_model_dir, inspect, ExportOptions, GraphKind};
use man::import::backbone::ImportOptions;
use man::import::{alike, aliked};
use man::limits::{Limits, MAX_THREADS};
use man::pipeline::{Given, KeypointSource, LoadOptions, MatchJob, ModelSource, CORRECT_PX};
use man::runtime::{RuntimeKind, RuntimeOptions};
use man::sfm::collection::{self, CollectionOptions, DatabaseInputs, Extraction, FeatureSource, ImageNames, PairPlan};
use man::sfm::colmap::{CameraModel, DatabaseOptions};
use man::sfm::jobs::{RunSummary, Shard};
use man::train::holdout::{generate, HoldOut};
use man::train::progress::{train, TrainOptions};
use man::train::scene::Motion;
use man::vision::detect::Detector;
use man::weights::{init_model_dir, ConfigSource};

#[derive(Parser)]
#[command(name = "man", version, about = "MAN: detector-oblivious multi-arm keypoint matching")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a deterministic random-init model directory from a preset or a config file.
    Init {
        /// One of the presets (see --help).
        #[arg(long, conflicts_with = "config", help = format!("preset: {}", PRESETS.join(", ")))]
        preset: Option<String>,
        /// A model config JSON instead of a preset.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed of the random initialisation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Replace a model already in OUT (its checkpoint and card would no longer match).
        #[arg(long)]
        force: bool,
        /// Output model directory.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Pair lists for image collections, in hloc's `name0 name1` format.
    #[command(subcommand)]
    Pairs(PairsCommand),
    /// Import a pretrained network as a model's backbone γ.
    #[command(subcommand)]
    Import(ImportCommand),
    /// Export a graph of a model as ONNX.
    Export {
        /// The model directory to export.
        model: PathBuf,
        /// full: images and keypoints in, matches out; matcher: descriptors in (γ run
        /// elsewhere); backbone: γ alone, the dense map (and score map) out; descriptors: an
        /// image and keypoints in, γ's descriptors there out.
        #[arg(long, value_parser = choice::<GraphKind>(), default_value_t = GraphKind::Full)]
        graph: GraphKind,
        /// ONNX opset, 17 to 21.
        #[arg(long, default_value_t = DEFAULT_OPSET)]
        opset: i64,
        /// Sinkhorn iterations (default: the model config's).
        #[arg(long)]
        sinkhorn_iters: Option<usize>,
        /// Also output the per-arm log assignment [1, arms, M+1, N+1].
        #[arg(long)]
        with_log_assignment: bool,
        /// Also output the auxiliary heads (overlap, depth regions).
        #[arg(long)]
        with_aux: bool,
        /// Sinkhorn as written in the spec (log) or in the stabilised scaling form (faster).
        #[arg(long, value_enum, default_value_t = FormArg::Scaling)]
        sinkhorn_form: FormArg,
        /// Iterations per exp in the scaling form (at least 1).
        #[arg(long, default_value_t = SinkhornForm::DEFAULT_BLOCK, value_parser = clap::value_parser!(u64).range(1..).map(|v| v as usize))]
        sinkhorn_block: usize,
        /// Match threshold built into the graph (default: the model's).
        #[arg(long)]
        match_threshold: Option<f32>,
        /// The .onnx file to write.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Keypoints and MAN's γ descriptors of every image of a collection, in hloc's features.h5
    /// (resumable: images already in OUT are skipped).
    Extract {
        #[command(flatten)]
        collection: Collection,
        /// Per-image keypoint files instead of a detector: DIR/<image name>.{json,csv,npy}.
        #[arg(long, conflicts_with = "detector")]
        keypoints: Option<PathBuf>,
        /// Every float dataset in float16, as hloc's `as_half`.
        #[arg(long)]
        half: bool,
        #[command(flatten)]
        run: RunArgs,
        /// The features file to write (or to complete).
        #[arg(short, long)]
        out: PathBuf,
    },
    /// MAN on the stored features of every pair of a pairs file, in hloc's matches.h5
    /// (resumable: pairs already in OUT are skipped).
    MatchPairs {
        /// hloc's pairs file: `name0 name1` per line.
        #[arg(long)]
        pairs: PathBuf,
        /// Features from `man extract` (made by the same model).
        #[arg(long, required_unless_present = "images")]
        features: Option<PathBuf>,
        /// Instead of --features: the images folder, features extracted on the way (not kept).
        #[arg(long, conflicts_with = "features")]
        images: Option<PathBuf>,
        #[command(flatten)]
        run: RunArgs,
        /// The matches file to write (or to complete).
        #[arg(short, long)]
        out: PathBuf,
    },
    /// One features.h5 or matches.h5 from the outputs of several shards.
    Merge {
        /// The shard outputs.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Replace OUT if it exists (merge writes a new file).
        #[arg(long)]
        force: bool,
        /// The merged file.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// A COLMAP database from features, matches and pairs, optionally with verified two-view
    /// geometries (what COLMAP's mapper reads).
    Colmap {
        /// The database to write (a new file).
        #[arg(long)]
        database: PathBuf,
        /// Features from `man extract`.
        #[arg(long)]
        features: PathBuf,
        /// Matches from `man match-pairs`.
        #[arg(long)]
        matches: PathBuf,
        /// The pairs file the matches were made from.
        #[arg(long)]
        pairs: PathBuf,
        /// COLMAP camera model of every camera.
        #[arg(long, value_parser = choice::<CameraModel>(), default_value_t = CameraModel::SimpleRadial)]
        camera_model: CameraModel,
        /// The focal length prior: this times the longest image side (COLMAP's default).
        #[arg(long, default_value_t = 1.2)]
        focal_factor: f64,
        /// One camera for all images (same camera, same size).
        #[arg(long)]
        single_camera: bool,
        /// Verify every pair (essential matrix and homography RANSAC, 4 px) into
        /// two_view_geometries.
        #[arg(long)]
        verify: bool,
        /// Also store the descriptors as COLMAP 4 stores ALIKED's (float32, type
        /// ALIKED_N16ROT), for COLMAP's ONNX matcher slot running `man export --graph colmap`.
        #[arg(long)]
        descriptors: bool,
    },
    /// Summarise an ONNX file: inputs, outputs, opset, nodes, parameters, embedded config.
    Inspect {
        /// An .onnx file (e.g. from `man export`).
        file: PathBuf,
    },
    /// Match two images: keypoints from a built-in detector or from files, then MAN.
    Match(MatchArgs),
    /// Relative-pose evaluation on a SuperGlue pairs file (AUC@5/10/20, P, M).
    Eval {
        /// SuperGlue's pairs file: `name0 name1 rot0 rot1 K0 K1 T_0to1` per line.
        #[arg(long)]
        pairs: PathBuf,
        /// Folder the pairs file's image names are relative to.
        #[arg(long)]
        images: PathBuf,
        /// Stop after this many pairs.
        #[arg(long)]
        max_pairs: Option<usize>,
        #[command(flatten)]
        common: EvalArgs,
    },
    /// Inference speed side by side: matcher and full graphs, single vs multi arm, tract vs
    /// onnxruntime, log vs scaling Sinkhorn, against the machine's sgemm rate.
    Bench(BenchArgs),
    /// Train a model on generated scenes with the paper's objective (design §6).
    Train {
        /// Training config JSON (model config, data, optimiser); see model/train/.
        #[arg(long)]
        config: PathBuf,
        /// Train up to this step (also the learning-rate schedule's horizon).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
        /// Model directory to write: weights, config, TRAINING.md, and the checkpoint.
        #[arg(long)]
        out: PathBuf,
        /// Continue from OUT/checkpoint.safetensors.
        #[arg(long)]
        resume: bool,
        /// Stop after this many minutes of wall time (with a checkpoint and the model written),
        /// even before --steps; resume later to go on.
        #[arg(long, value_parser = positive("minutes"))]
        minutes: Option<f64>,
    },
    /// Write held-out generated pairs (images + SuperGlue pairs file) for `man eval`.
    Generate {
        /// The training config whose image size and textures the pairs use.
        #[arg(long)]
        config: PathBuf,
        /// Pairs to write.
        #[arg(long, default_value_t = 100)]
        pairs: usize,
        /// Instead of pairs, this many views of one scene (images/ and cameras.json), for
        /// structure-from-motion.
        #[arg(long)]
        views: Option<usize>,
        /// Instead of scene pairs, homographic pairs of the config's validation photographs
        /// (a frozen-γ config), as Oxford-style sequences NNNN/{img1,img2}.png + H1to2p.
        #[arg(long, conflicts_with = "views")]
        homographic: bool,
        /// Scene pairs with large viewpoint changes (up to 4 m, ±1 rad of roll, 0.5–2× zoom)
        /// instead of training's small ones: the hold-out a positional shortcut fails.
        #[arg(long, conflicts_with_all = ["views", "homographic"])]
        wide: bool,
        /// A stream seed; use one no training run uses.
        #[arg(long, default_value_t = 1_000_003)]
        seed: u64,
        /// Folder to write: pairs.txt and images/.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Homography evaluation on Oxford/HPatches-style folders (img1..imgK, H1toKp).
    EvalHomography {
        /// Sequence folders, each img1…imgK and H1to2p…H1toKp (Oxford, HPatches).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[command(flatten)]
        common: EvalArgs,
    },
}

#[derive(Subcommand)]
enum PairsCommand {
    /// Every pair of images once.
    Exhaustive {
        #[command(flatten)]
        images: ImageList,
        /// The pairs file to write, one `name0 name1` per line.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Each image with the next K, plus every N-th image after them (loop closure).
    Sequential {
        #[command(flatten)]
        images: ImageList,
        /// Neighbours after each image.
        #[arg(long)]
        window: usize,
        /// Also pair each image with every N-th image beyond its window (0: none).
        #[arg(long, default_value_t = 0)]
        loop_closure: usize,
        /// The pairs file to write, one `name0 name1` per line.
        #[arg(short, long)]
        out: PathBuf,
    },
}

/// An images folder, and optionally which of its images.
#[derive(clap::Args)]
struct Collection {
    /// The images folder; image names are relative to it.
    #[arg(long)]
    images: PathBuf,
    /// One image name per line (default: every image below --images).
    #[arg(long)]
    image_list: Option<PathBuf>,
}

impl Collection {
    fn names(&self) -> ImageNames<'_> {
        match &self.image_list {
            Some(list) => ImageNames::List(list),
            None => ImageNames::Below(&self.images),
        }
    }
}

/// The model and pipeline of a collection run, how it is spread, and how often it saves.
#[derive(clap::Args)]
struct RunArgs {
    /// Model directory (default: the embedded model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Only this share of the list, K of N (1-based): run N such jobs, then `man merge`.
    #[arg(long, default_value = "1/1")]
    shard: Shard,
    /// Save the output after this many new results (an interruption loses at most these).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..).map(|v| v as usize))]
    save_every: usize,
}

impl RunArgs {
    /// One item per thread, each on a single-threaded runtime.
    fn options(&self) -> CollectionOptions<'_> {
        let source = self.model.as_deref().map_or(ModelSource::Default, ModelSource::Dir);
        let pipeline = &self.pipeline;
        CollectionOptions {
            model: pipeline.model(source),
            detector: pipeline.detector,
            max_keypoints: pipeline.max_keypoints,
            resize: pipeline.resize,
            jobs: pipeline.threads,
            shard: self.shard,
            save_every: self.save_every,
            rotation_search: pipeline.rotation_search,
        }
    }
}

/// The images of a collection: a list file, or a folder listed recursively.
#[derive(clap::Args)]
#[group(required = true, multiple = false)]
struct ImageList {
    /// One image name per line, relative to the images folder.
    #[arg(long)]
    image_list: Option<PathBuf>,
    /// List this folder recursively instead (names relative to it).
    #[arg(long)]
    images: Option<PathBuf>,
}

impl ImageList {
    fn names(&self) -> ImageNames<'_> {
        match (&self.image_list, &self.images) {
            (Some(list), _) => ImageNames::List(list),
            (None, Some(dir)) => ImageNames::Below(dir),
            (None, None) => unreachable!("clap requires --image-list or --images"),
        }
    }
}

#[derive(Subcommand)]
enum ImportCommand {
    /// ALIKE (Zhao et al., 2022; BSD-3) from its PyTorch checkpoint, read without executing
    /// it: every BatchNorm folded, the `alike` backbone, and a matcher initialised or copied.
    Alike(ImportArgs),
    /// ALIKED (Zhao et al., 2023; BSD-3) from its PyTorch checkpoint, read without executing
    /// it: every BatchNorm folded, the `aliked` backbone (deformable blocks, the SDDH head),
    /// and a matcher initialised or copied.
    Aliked(ImportArgs),
}

/// A pretrained network's checkpoint and the model made of it.
#[derive(clap::Args)]
struct ImportArgs {
    /// The checkpoint (`alike-n.pth`, `aliked-n16rot.pth`, … in weights/).
    #[arg(long)]
    pth: PathBuf,
    /// The variant: t, s, n or l for ALIKE, t16, n16, n16rot or n32 for ALIKED (default:
    /// inferred from the tensor shapes; given, it is checked).
    #[arg(long)]
    variant: Option<String>,
    /// The matcher's structure, initialised as `man init` does.
    #[arg(long, default_value = "tiny", conflicts_with = "matcher_from")]
    preset: String,
    /// Seed of the matcher's random initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Copy the matcher from this model instead (same descriptor width).
    #[arg(long)]
    matcher_from: Option<PathBuf>,
    /// The network's license text (default: LICENSE beside the checkpoint).
    #[arg(long)]
    license: Option<PathBuf>,
    /// Replace a model already in OUT.
    #[arg(long)]
    force: bool,
    /// Output model directory.
    #[arg(short, long)]
    out: PathBuf,
}

impl ImportArgs {
    fn options(&self) -> ImportOptions<'_> {
        ImportOptions {
            pth: &self.pth,
            variant: self.variant.as_deref(),
            preset: &self.preset,
            seed: self.seed,
            matcher_from: self.matcher_from.as_deref(),
            license: self.license.as_deref(),
            force: self.force,
        }
    }
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Matchers to compare, each a row of the table.
    #[arg(long, value_parser = choice::<MatcherKind>(), value_delimiter = ',', default_value = "man")]
    matcher: Vec<MatcherKind>,
    /// Model directory (default: the embedded model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Also score another matcher's results: a folder of per-pair `.npz` files in SuperGlue's
    /// format (`{stem0}_{stem1}_matches.npz`; for sequences in a subfolder per sequence), e.g.
    /// from model/baselines/opencv_sift.py. Repeatable; each is a row.
    #[arg(long)]
    matches: Vec<PathBuf>,
    /// Run the model's matchers on each pair's keypoints from its match file in this folder
    /// (same names and format as --matches) instead of a detector's: e.g. SIFT's keypoints.
    #[arg(long, conflicts_with = "detector")]
    keypoints_from: Option<PathBuf>,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Write the summaries and per-pair results as JSON.
    #[arg(short, long)]
    out: Option<PathBuf>,
}

impl EvalArgs {
    fn evaluation(&self) -> Evaluation<'_> {
        let source = self.model.as_deref().map_or(ModelSource::Default, ModelSource::Dir);
        Evaluation {
            matchers: &self.matcher,
            model: self.pipeline.model(source),
            keypoints: self.pipeline.detector(),
            keypoints_from: self.keypoints_from.as_deref(),
            resize: self.pipeline.resize,
            match_files: &self.matches,
            rotation_search: self.pipeline.rotation_search,
        }
    }
}

/// Detection, resizing and runtime, shared by `match` and the evaluations.
#[derive(clap::Args)]
struct PipelineArgs {
    /// The built-in keypoint detector (ALIKE's score map needs a model with an ALIKE γ).
    #[arg(long, value_parser = choice::<Detector>(), default_value_t = Detector::Harris)]
    detector: Detector,
    /// Keypoints per image from a built-in detector, its strongest (keypoint files are used whole).
    #[arg(long, default_value_t = 1024)]
    max_keypoints: usize,
    /// Resize so the longest side is this many pixels (the paper: 1600 outdoors, 640 indoors).
    #[arg(long)]
    resize: Option<usize>,
    /// The ONNX runtime: tract (pure Rust) or ort (onnxruntime, in builds with `--features ort`).
    #[arg(long, value_parser = choice::<RuntimeKind>(), default_value_t = RuntimeKind::Tract)]
    runtime: RuntimeKind,
    /// Keep a match only where every arm's probability exceeds this, in [0, 1) (default: the
    /// model's `match_threshold`).
    #[arg(long)]
    match_threshold: Option<f32>,
    /// Threads of the graph runtime (1 to 256).
    #[arg(long, default_value_t = 2, value_parser = threads)]
    threads: usize,
    /// Refuse images larger than this after --resize, in megapixels.
    #[arg(long, default_value_t = Limits::default().max_megapixels, value_parser = positive("megapixels"))]
    max_megapixels: f64,
    /// Refuse runs whose estimated memory exceeds this, in GiB (keypoints and image sizes
    /// decide it, and decoding an image before --resize).
    #[arg(long, default_value_t = Limits::default().max_memory_gb, value_parser = positive("GiB"))]
    max_memory_gb: f64,
    /// Also match image 1 turned by 90°, 180° and 270° (exact pixel turns) and keep the turn
    /// whose matches one relative pose explains best: for pairs turned beyond what the
    /// descriptors survive. Image 1 is described four times and matched four times, so the
    /// match stage takes about four times as long. `extract` stores the turned descriptors
    /// too (`descriptors_turned`), which `match-pairs --rotation-search` needs.
    #[arg(long)]
    rotation_search: bool,
}

impl PipelineArgs {
    fn model<'a>(&self, source: ModelSource<'a>) -> LoadOptions<'a> {
        let limits = Limits { max_megapixels: self.max_megapixels, max_memory_gb: self.max_memory_gb };
        let runtime = RuntimeOptions::new(self.runtime, self.threads).with_limits(limits);
        LoadOptions { match_threshold: self.match_threshold, ..LoadOptions::new(source, runtime) }
    }

    fn detector(&self) -> KeypointSource<'static> {
        KeypointSource::Detector { detector: self.detector, max_keypoints: self.max_keypoints }
    }
}

/// What `man bench` times, and how.
#[derive(clap::Args)]
struct BenchArgs {
    /// Model presets to time (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "superglue-size,tiny")]
    presets: Vec<String>,
    /// Keypoints per image for the matcher graphs (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "512,1024,2048")]
    keypoints: Vec<usize>,
    /// Image sizes WxH for the full graph.
    #[arg(long, value_delimiter = ',', default_value = "640x480,1600x1200", value_parser = man::bench::parse_image_size)]
    images: Vec<(usize, usize)>,
    /// Sinkhorn iterations of the timed graphs.
    #[arg(long, default_value_t = 100)]
    sinkhorn_iters: usize,
    /// Timed runs per measurement (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Threads of the runtimes and of the sgemm reference (1 to 256).
    #[arg(long, default_value_t = 2, value_parser = threads)]
    threads: usize,
    /// Runtimes to compare (comma-separated).
    #[arg(long, value_parser = choice::<RuntimeKind>(), value_delimiter = ',', default_value = "tract,ort")]
    runtimes: Vec<RuntimeKind>,
    /// ALIKE variants whose backbones are timed beside the presets' (t, s, n, l; `none`
    /// for none).
    #[arg(long, value_delimiter = ',', default_value = "t,n")]
    alike: Vec<String>,
    /// Time only the backbone graphs (VGG of each preset, ALIKE variants).
    #[arg(long)]
    backbones_only: bool,
    /// Print JSON instead of the table.
    #[arg(long)]
    json: bool,
    /// Instead of timing, profile one tract run (after a first, untimed one) of each preset's multi-arm matcher graph
    /// (per keypoint count), backbone graph and full graph (per image size, 1024
    /// keypoints), and of each ALIKE variant's backbone and descriptors graph (1024
    /// keypoints): node times by spec component, by operator, and the slowest nodes.
    #[arg(long)]
    profile: bool,
    /// Instead, time the main job as `man match` runs it, stage by stage (decode, detect,
    /// backbone x2, matcher, full graph, end to end, and the plan building a fresh process
    /// pays), per runtime, on a generated pair of each `--images` size or on `--pair`.
    #[arg(long)]
    pipeline: bool,
    /// With --pipeline: a real pair to time (comma-separated), at its own size.
    #[arg(long, value_delimiter = ',', num_args = 1, requires = "pipeline")]
    pair: Option<Vec<PathBuf>>,
    /// With --pipeline: the model directory (default: the embedded model); with --profile:
    /// profile this model's graphs instead of the presets'.
    #[arg(long)]
    model: Option<PathBuf>,
    /// With --pipeline: keypoints per image.
    #[arg(long, default_value_t = 1024, requires = "pipeline")]
    pipeline_keypoints: usize,
    /// With --pipeline: the keypoint detector.
    #[arg(long, value_parser = choice::<Detector>(), default_value_t = Detector::Harris, requires = "pipeline")]
    detector: Detector,
}

/// The Sinkhorn form's name on the command line (its block size is its own flag).
#[derive(Clone, Copy, clap::ValueEnum)]
enum FormArg {
    Log,
    Scaling,
}

impl FormArg {
    fn form(self, block: usize) -> SinkhornForm {
        match self {
            FormArg::Log => SinkhornForm::Log,
            FormArg::Scaling => SinkhornForm::Scaling { block },
        }
    }
}

#[derive(clap::Args)]
struct MatchArgs {
    /// The first image (PNG, JPEG, PGM/PPM, …).
    image0: PathBuf,
    /// The second image.
    image1: PathBuf,
    /// Model directory (default: the model embedded in the binary).
    #[arg(long, conflicts_with = "onnx")]
    model: Option<PathBuf>,
    /// An exported full graph instead of a model directory.
    #[arg(long)]
    onnx: Option<PathBuf>,
    /// Keypoints of image0 (JSON, CSV or .npy; x, y in pixels per row).
    #[arg(long, requires = "keypoints1", conflicts_with = "detector")]
    keypoints0: Option<PathBuf>,
    /// Keypoints of image1, in the same formats.
    #[arg(long, requires = "keypoints0")]
    keypoints1: Option<PathBuf>,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Write the result: JSON, or SuperGlue's .npz when the name ends in .npz.
    #[arg(short, long)]
    out: Option<PathBuf>,
    /// Draw the matches side by side into this PNG.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Ground-truth homography (3x3 text) from image0 to image1: colours the drawing by
    /// correctness (3 px) and reports the share of correct matches.
    #[arg(long)]
    homography: Option<PathBuf>,
}

fn report_run(summary: &RunSummary, what: &str, out: &std::path::Path) {
    let rate = summary.seconds_per_item.map_or(String::new(), |s| format!(", {:.3} s per item", s));
    println!("{} {what} done, {} skipped{rate}: {}", summary.done, summary.skipped, out.display());
}

/// A thread count, 1 to `MAX_THREADS`.
fn threads(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        _ => Err(format!("`{text}` is not a thread count from 1 to {MAX_THREADS}")),
    }
}

/// A parser of a positive, finite number of `unit`s: a NaN, infinite or zero limit would
/// switch it off or refuse everything.
fn positive(unit: &'static str) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |text| match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{text}` is not a positive number of {unit}")),
    }
}

/// A parser for a library enum: its names are the possible values `--help` lists.
fn choice<T: Choice>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|v| v.name()))
        .map(|name| *T::ALL.iter().find(|v| v.name() == name).expect("a listed value"))
}

/// A report as JSON, or as its table.
fn print_report<T: Serialize>(report: &T, json: bool, table: impl Fn(&T) -> String) {
    match json {
        true => println!("{}", serde_json::to_string_pretty(report).expect("a report serialises")),
        false => print!("{}", table(report)),
    }
}

fn main() -> ExitCode {
    man::runtime::keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", man::error::report(&e));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> man::Result<()> {
    match cli.command {
        Command::Init { preset, config, seed, force, out } => {
            let source = match (&preset, &config) {
                (Some(name), None) => ConfigSource::Preset(name),
                (None, Some(path)) => ConfigSource::File(path),
                _ => return Err(man::Error::Argument("give --preset NAME or --config FILE".into())),
            };
            let parameters = init_model_dir(&source, seed, force, &out)?;
            println!("wrote {} ({parameters} parameters, {source}, seed {seed})", out.display());
        }
        Command::Pairs(command) => {
            let (images, plan, out) = match &command {
                PairsCommand::Exhaustive { images, out } => (images, PairPlan::Exhaustive, out),
                PairsCommand::Sequential { images, window, loop_closure, out } => {
                    (images, PairPlan::Sequential { window: *window, loop_closure: *loop_closure }, out)
                }
            };
            let count = collection::write_pair_list(images.names(), plan, out)?;
            println!("wrote {count} pairs to {}", out.display());
        }
        Command::Import(command) => {
            let (imported, out) = match &command {
                ImportCommand::Alike(args) => (alike::import_model_dir(&args.options(), &args.out)?, &args.out),
                ImportCommand::Aliked(args) => (aliked::import_model_dir(&args.options(), &args.out)?, &args.out),
            };
            println!("wrote {} ({imported})", out.display());
        }
        Command::Export {
            model,
            graph,
            opset,
            sinkhorn_iters,
            with_log_assignment,
            with_aux,
            sinkhorn_form,
            sinkhorn_block,
            match_threshold,
            out,
        } => {
            let options = ExportOptions {
                graph,
                opset,
                sinkhorn_iterations: sinkhorn_iters,
                with_log_assignment,
                with_aux,
                sinkhorn_form: sinkhorn_form.form(sinkhorn_block),
            };
            let bytes = export_model_dir(&model, match_threshold, &options, &out)?;
            println!("wrote {} ({graph} graph, opset {opset}, {bytes} bytes)", out.display());
        }
        Command::Extract { collection, keypoints, half, run, out } => {
            let extraction = Extraction {
                images: &collection.images,
                names: collection.names(),
                keypoint_files: keypoints.as_deref(),
                half,
            };
            report_run(&collection::extract(&extraction, &run.options(), &out)?, "images", &out);
        }
        Command::MatchPairs { pairs, features, images, run, out } => {
            let features = match (&features, &images) {
                (Some(file), _) => FeatureSource::File(file),
                (None, Some(dir)) => FeatureSource::Images(dir),
                (None, None) => unreachable!("clap requires --features or --images"),
            };
            report_run(&collection::match_pairs(&pairs, features, &run.options(), &out)?, "pairs", &out);
        }
        Command::Merge { inputs, force, out } => {
            let paths: Vec<&std::path::Path> = inputs.iter().map(PathBuf::as_path).collect();
            let entries = collection::merge(&paths, &out, force)?;
            println!("merged {entries} entries from {} files into {}", paths.len(), out.display());
        }
        Command::Colmap {
            database,
            features,
            matches,
            pairs,
            camera_model,
            focal_factor,
            single_camera,
            verify,
            descriptors,
        } => {
            let inputs = DatabaseInputs { features: &features, matches: &matches, pairs: &pairs };
            let options = DatabaseOptions { camera_model, focal_factor, single_camera, verify, descriptors };
            let summary = collection::colmap_database(&inputs, &options, &database)?;
            let verified = if verify { format!(", {} verified", summary.verified) } else { String::new() };
            println!(
                "wrote {}: {} images, {} matched pairs{verified}",
                database.display(),
                summary.images,
                summary.pairs
            );
        }
        Command::Inspect { file } => {
            let bytes = std::fs::read(&file).map_err(|e| man::Error::io(&file, e))?;
            print!("{}", inspect::summarize(&bytes, &file.display().to_string())?);
        }
        Command::Match(args) => {
            let source = match (&args.model, &args.onnx) {
                (Some(dir), _) => ModelSource::Dir(dir),
                (None, Some(file)) => ModelSource::Onnx(file),
                (None, None) => ModelSource::Default,
            };
            let keypoints = match (&args.keypoints0, &args.keypoints1) {
                (Some(k0), Some(k1)) => KeypointSource::Given([Given::File(k0), Given::File(k1)]),
                _ => args.pipeline.detector(),
            };
            let job = MatchJob {
                images: [&args.image0, &args.image1],
                keypoints,
                resize: args.pipeline.resize,
                homography: args.homography.as_deref(),
                out: args.out.as_deref(),
                viz: args.viz.as_deref(),
                rotation_search: args.pipeline.rotation_search,
            };
            let outcome = job.run(&args.pipeline.model(source))?;
            let (report, t) = (&outcome.report, &outcome.report.timings);
            let (k0, k1, m) = (report.keypoints0.len(), report.keypoints1.len(), report.matches.len());
            let correct = outcome.correct.map_or(String::new(), |c| format!(", {c} correct within {CORRECT_PX} px"));
            println!(
                "{k0} keypoints / {k1} keypoints, {m} matches{correct} ({}: load {:.0} ms, keypoints {:.0} ms, match {:.0} ms)",
                args.pipeline.runtime, t.load_ms, t.keypoints_ms, t.match_ms
            );
        }
        Command::Eval { pairs, images, max_pairs, common } => {
            let benchmark = Benchmark::pose(&pairs, &images, max_pairs)?;
            common.evaluation().run_and_print(&benchmark, common.out.as_deref())?;
        }
        Command::EvalHomography { dirs, common } => {
            let benchmark = Benchmark::Homography { sequences: &dirs };
            common.evaluation().run_and_print(&benchmark, common.out.as_deref())?;
        }
        Command::Bench(args) => bench(args)?,
        Command::Train { config, steps, out, resume, minutes } => {
            let trained = train(&config, &out, &TrainOptions { steps: steps as usize, resume, minutes })?;
            println!("wrote {} (step {}, {:.0} s)", out.display(), trained.step, trained.elapsed_seconds);
        }
        Command::Generate { config, pairs, views, homographic, wide, seed, out } => {
            let what = match (views, homographic) {
                (Some(views), _) => HoldOut::Views(views),
                (None, true) => HoldOut::Homographic(pairs),
                (None, false) => HoldOut::ScenePairs(pairs, if wide { Motion::Wide } else { Motion::Small }),
            };
            println!("wrote {} to {}", generate(&config, what, seed, &out)?, out.display());
        }
    }
    Ok(())
}

fn bench(args: BenchArgs) -> man::Result<()> {
    let progress = |case: &str| eprintln!("bench: {case}");
    if args.model.is_some() && !args.pipeline && !args.profile {
        return Err(man::Error::Argument("--model goes with --pipeline or --profile".into()));
    }
    if args.pipeline {
        let pair = match args.pair.as_deref() {
            None => None,
            Some([a, b]) => Some([a.clone(), b.clone()]),
            Some(_) => return Err(man::Error::Argument("--pair takes two images, A,B".into())),
        };
        let options = man::bench::pipeline::PipelineOptions {
            model: args.model,
            images: args.images,
            pair,
            keypoints: args.pipeline_keypoints,
            detector: args.detector,
            repeats: args.repeats,
            threads: args.threads,
            runtimes: args.runtimes,
            memory: None,
        };
        let report = man::bench::pipeline::run(&options, &progress)?;
        print_report(&report, args.json, man::bench::pipeline::table);
        return Ok(());
    }
    let options = man::bench::BenchOptions {
        presets: args.presets,
        keypoints: args.keypoints,
        images: args.images,
        iterations: args.sinkhorn_iters,
        repeats: args.repeats,
        threads: args.threads,
        runtimes: args.runtimes,
        alike: args.alike.into_iter().filter(|v| v != "none").collect(),
        backbones_only: args.backbones_only,
        model: args.model,
        memory: None,
    };
    match args.profile {
        true => print_report(&man::bench::profile(&options, &progress)?, args.json, |p| man::bench::profile_table(p)),
        false => print_report(&man::bench::run(&options, &progress)?, args.json, man::bench::table),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every argument of every subcommand says what it is in `--help`.
    #[test]
    fn every_argument_has_help() {
        fn undocumented(command: &clap::Command, path: &str, out: &mut Vec<String>) {
            for arg in command.get_arguments() {
                if arg.get_help().is_none() && !["help", "version"].contains(&arg.get_id().as_str()) {
                    out.push(format!("{path} {}", arg.get_id()));
                }
            }
            for sub in command.get_subcommands() {
                undocumented(sub, &format!("{path} {}", sub.get_name()), out);
            }
        }
        let mut missing = Vec::new();
        undocumented(&super::Cli::command(), "man", &mut missing);
        assert!(missing.is_empty(), "arguments without help: {missing:#?}");
    }
}
