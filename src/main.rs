//! The `man` command line: parses, calls the library, prints.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};

use man::choice::Choice;
use man::config::{ModelConfig, PRESETS};
use man::eval::pairs::read_pairs;
use man::eval::report::{summarize_homography, summarize_pose, table, Report};
use man::eval::run::{evaluate_homography, evaluate_pose, PairMatcher};
use man::eval::MatcherKind;
use man::geometry::homography::Homography;
use man::graph::builder::DEFAULT_OPSET;
use man::graph::sinkhorn::SinkhornForm;
use man::graph::{build_graph, encode, inspect, ExportOptions, GraphKind};
use man::import::alike::{self, MatcherSource};
use man::limits::{Limits, MAX_THREADS};
use man::output::{check_outputs, write_atomic};
use man::pipeline::{load_model, load_pair_graphs, match_files, Given, KeypointSource, ModelSource};
use man::runtime::{DescriptorGraph, RuntimeKind};
use man::sfm::colmap::{write_database, CameraModel, DatabaseOptions};
use man::sfm::features::{Extractor, KeypointFiles};
use man::sfm::h5::H5File;
use man::sfm::jobs::{self, RunOptions, RunSummary, Shard};
use man::sfm::matching::{pair_key, FeatureMatcher};
use man::train::holdout::{write_holdout, write_homographic, write_views};
use man::train::homographic::PhotoPairParams;
use man::train::scene::{Motion, SceneParams, TexturePool};
use man::train::trainer::{Event, TrainConfig, Trainer};
use man::vision::detect::Detector;
use man::vision::viz::{render, save_png, Colouring};
use man::weights::{check_new_model_dir, load_model_dir, save_model_dir, Weights};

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
    Bench {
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
    },
    /// Train a model on generated scenes with the paper's objective (SPEC §6).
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
        #[arg(long, value_parser = minutes)]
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
    fn names(&self) -> man::Result<Vec<String>> {
        match &self.image_list {
            Some(list) => man::sfm::pairs::read_image_list(list),
            None => man::sfm::pairs::list_images(&self.images),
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
    fn source(&self) -> ModelSource<'_> {
        self.model.as_deref().map_or(ModelSource::Default, ModelSource::Dir)
    }

    /// γ's descriptors graph, single-threaded (one image per thread).
    fn describer(&self) -> man::Result<DescriptorGraph> {
        load_model(self.source(), GraphKind::Descriptors, self.pipeline.runtime, 1, None)?.into_descriptors()
    }

    /// The features of images under `images`, with this run's detector, resize and limits.
    fn extractor<'a>(
        &'a self,
        describer: &'a DescriptorGraph,
        images: &'a std::path::Path,
        keypoint_files: Option<KeypointFiles>,
        half: bool,
    ) -> man::Result<Extractor<'a>> {
        let pipeline = &self.pipeline;
        Ok(Extractor {
            describer,
            images,
            keypoints: pipeline.detector().resolve(&self.source(), pipeline.runtime, 1)?,
            keypoint_files,
            resize: pipeline.resize,
            limits: pipeline.limits(),
            half,
        })
    }

    /// One item per thread, each on a single-threaded runtime.
    fn options(&self) -> RunOptions {
        RunOptions { jobs: self.pipeline.threads, save_every: self.save_every }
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
    fn names(&self) -> man::Result<Vec<String>> {
        match (&self.image_list, &self.images) {
            (Some(list), _) => man::sfm::pairs::read_image_list(list),
            (None, Some(dir)) => man::sfm::pairs::list_images(dir),
            (None, None) => Err(man::Error::Argument("give --image-list FILE or --images DIR".into())),
        }
    }
}

#[derive(Subcommand)]
enum ImportCommand {
    /// ALIKE (Zhao et al., 2022; BSD-3) from its PyTorch checkpoint, read without executing
    /// it: every BatchNorm folded, the `alike` backbone, and a matcher initialised or copied.
    Alike {
        /// The checkpoint (`alike-t.pth`, `alike-n.pth`, …).
        #[arg(long)]
        pth: PathBuf,
        /// t, s, n or l (default: inferred from the tensor shapes; given, it is checked).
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
        /// ALIKE's license text (default: LICENSE beside the checkpoint).
        #[arg(long)]
        license: Option<PathBuf>,
        /// Replace a model already in OUT.
        #[arg(long)]
        force: bool,
        /// Output model directory.
        #[arg(short, long)]
        out: PathBuf,
    },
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
    #[arg(long, default_value_t = Limits::default().max_megapixels)]
    max_megapixels: f64,
    /// Refuse runs whose estimated memory exceeds this, in GiB (keypoints and image sizes
    /// decide it).
    #[arg(long, default_value_t = Limits::default().max_memory_gb)]
    max_memory_gb: f64,
}

impl PipelineArgs {
    fn limits(&self) -> Limits {
        Limits { max_megapixels: self.max_megapixels, max_memory_gb: self.max_memory_gb }
    }

    fn detector(&self) -> KeypointSource<'static> {
        KeypointSource::Detector { detector: self.detector, max_keypoints: self.max_keypoints }
    }
}

/// The Sinkhorn form's name on the command line (its block size is its own flag).
#[derive(Clone, Copy, clap::ValueEnum)]
enum FormArg {
    Log,
    Scaling,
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

/// A positive, finite number of minutes.
fn minutes(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(m) if m.is_finite() && m > 0.0 => Ok(m),
        _ => Err(format!("`{text}` is not a positive number of minutes")),
    }
}

/// A parser for a library enum: its names are the possible values `--help` lists.
fn choice<T: Choice>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|v| v.name()))
        .map(|name| *T::ALL.iter().find(|v| v.name() == name).expect("a listed value"))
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
        Command::Pairs(command) => {
            let (images, out) = match &command {
                PairsCommand::Exhaustive { images, out } | PairsCommand::Sequential { images, out, .. } => {
                    (images, out)
                }
            };
            let list: Vec<&std::path::Path> = images.image_list.iter().map(PathBuf::as_path).collect();
            check_outputs(&list, &[("-o", out)])?;
            let names = images.names()?;
            let pairs = match &command {
                PairsCommand::Exhaustive { .. } => man::sfm::pairs::exhaustive(&names),
                PairsCommand::Sequential { window, loop_closure, .. } => {
                    man::sfm::pairs::sequential(&names, *window, *loop_closure)?
                }
            };
            man::sfm::pairs::write_pairs(out, &pairs)?;
            println!("wrote {} pairs to {}", pairs.len(), out.display());
        }
        Command::Extract { collection, keypoints, half, run, out } => {
            let mut inputs: Vec<&std::path::Path> = collection.image_list.iter().map(PathBuf::as_path).collect();
            inputs.extend(run.model.as_deref());
            check_outputs(&inputs, &[("-o", &out)])?;
            let names = run.shard.select(&collection.names()?);
            let describer = run.describer()?;
            let extractor = run.extractor(&describer, &collection.images, keypoints.map(KeypointFiles), half)?;
            let mut file = H5File::open(&out)?;
            extractor.check_resumable(&file, &out)?;
            let summary = jobs::run(
                &names,
                String::clone,
                |n| extractor.extract(n),
                &mut file,
                Some(&out),
                run.options(),
                "images",
            )?;
            report_run(&summary, "images", &out);
        }
        Command::MatchPairs { pairs, features, images, run, out } => {
            let mut inputs: Vec<&std::path::Path> = vec![&pairs];
            inputs.extend(features.as_deref().into_iter().chain(run.model.as_deref()));
            check_outputs(&inputs, &[("-o", &out)])?;
            let list = run.shard.select(&man::sfm::pairs::read_pairs(&pairs)?);
            let (source, pipeline) = (run.source(), &run.pipeline);
            let matcher = load_model(source, GraphKind::Matcher, pipeline.runtime, 1, pipeline.match_threshold)?
                .into_matcher()?;
            let (stored, origin) = match (&features, &images) {
                (Some(path), _) => (H5File::open(path)?, path.clone()),
                (None, Some(dir)) => {
                    let describer = run.describer()?;
                    let extractor = run.extractor(&describer, dir, None, false)?;
                    let names: Vec<String> = man::sfm::pairs::images_of(&list).into_iter().map(String::from).collect();
                    let mut file = H5File::default();
                    jobs::run(
                        &names,
                        String::clone,
                        |n| extractor.extract(n),
                        &mut file,
                        None,
                        run.options(),
                        "images",
                    )?;
                    (file, dir.clone())
                }
                (None, None) => unreachable!("clap requires --features or --images"),
            };
            let pair_matcher = FeatureMatcher { matcher: &matcher, features: &stored, origin: &origin };
            pair_matcher.check(&list)?;
            let mut file = H5File::open(&out)?;
            let key = |(a, b): &(String, String)| pair_key(a, b);
            let work = |(a, b): &(String, String)| pair_matcher.match_pair(a, b);
            let summary = jobs::run(&list, key, work, &mut file, Some(&out), run.options(), "pairs")?;
            report_run(&summary, "pairs", &out);
        }
        Command::Merge { inputs, out } => {
            let paths: Vec<&std::path::Path> = inputs.iter().map(PathBuf::as_path).collect();
            check_outputs(&paths, &[("-o", &out)])?;
            let merged = jobs::merge(&paths)?;
            merged.save(&out)?;
            println!("merged {} entries from {} files into {}", merged.entries.len(), paths.len(), out.display());
        }
        Command::Colmap { database, features, matches, pairs, camera_model, focal_factor, single_camera, verify } => {
            check_outputs(&[&features, &matches, &pairs], &[("--database", &database)])?;
            let list = man::sfm::pairs::read_pairs(&pairs)?;
            let options = DatabaseOptions { camera_model, focal_factor, single_camera, verify };
            let (f, m) = (H5File::open(&features)?, H5File::open(&matches)?);
            let summary = write_database(&database, (&f, &features), (&m, &matches), &list, &options)?;
            println!(
                "wrote {}: {} images, {} matched pairs{}",
                database.display(),
                summary.images,
                summary.pairs,
                if verify { format!(", {} verified", summary.verified) } else { String::new() }
            );
        }
        Command::Import(ImportCommand::Alike { pth, variant, preset, seed, matcher_from, license, force, out }) => {
            check_new_model_dir(&out, force)?;
            let preset_config = ModelConfig::preset(&preset)?;
            let (matcher, described) = match &matcher_from {
                Some(dir) => (MatcherSource::Model(dir), format!("copied from `{}`", dir.display())),
                None => (
                    MatcherSource::Init { config: &preset_config, seed },
                    format!("`{preset}` initialised (seed {seed})"),
                ),
            };
            let imported = alike::import(&pth, variant.as_deref(), matcher)?;
            let license = license.unwrap_or_else(|| alike::license_beside(&pth));
            alike::save(&imported, &out, &license, &alike::card(&imported, &pth, &described))?;
            println!(
                "wrote {} (ALIKE-{} backbone, matcher {described}, {} parameters)",
                out.display(),
                imported.variant.name,
                imported.weights.parameter_count()
            );
        }
        Command::Init { preset, config, seed, force, out } => {
            let (config, source) = match (preset, config) {
                (Some(name), None) => (ModelConfig::preset(&name)?, format!("preset `{name}`")),
                (None, Some(path)) => {
                    let text = std::fs::read_to_string(&path).map_err(|e| man::Error::io(&path, e))?;
                    let config = ModelConfig::from_json(&text)
                        .map_err(|e| man::Error::config("", format!("{}: {e}", path.display())))?;
                    (config, format!("config `{}`", path.display()))
                }
                _ => return Err(man::Error::Argument("give --preset NAME or --config FILE".into())),
            };
            check_new_model_dir(&out, force)?;
            let weights = Weights::init(&config, seed)?;
            let card = man::weights::random_init_card(&weights, &source, seed);
            save_model_dir(&out, &weights, &card)?;
            println!("wrote {} ({} parameters, {source}, seed {seed})", out.display(), weights.parameter_count());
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
            let model_files = [model.join(man::weights::WEIGHTS_FILE), model.join(man::weights::CONFIG_FILE)];
            check_outputs(&[&model_files[0], &model_files[1]], &[("-o", &out)])?;
            let mut weights = load_model_dir(&model)?;
            if let Some(threshold) = match_threshold {
                weights.set_match_threshold(threshold)?;
            }
            let sinkhorn_form = match sinkhorn_form {
                FormArg::Log => SinkhornForm::Log,
                FormArg::Scaling => SinkhornForm::Scaling { block: sinkhorn_block },
            };
            let options = ExportOptions {
                graph,
                opset,
                sinkhorn_iterations: sinkhorn_iters,
                with_log_assignment,
                with_aux,
                sinkhorn_form,
            };
            let bytes = encode(&build_graph(&weights, &options)?);
            write_atomic(&out, &bytes)?;
            println!("wrote {} ({graph} graph, opset {opset}, {} bytes)", out.display(), bytes.len());
        }
        Command::Match(args) => match_images(args)?,
        Command::Bench {
            presets,
            keypoints,
            images,
            sinkhorn_iters,
            repeats,
            threads,
            runtimes,
            alike,
            backbones_only,
            json,
            profile,
            pipeline,
            pair,
            model,
            pipeline_keypoints,
            detector,
        } => {
            let progress = |case: &str| eprintln!("bench: {case}");
            if model.is_some() && !pipeline && !profile {
                return Err(man::Error::Argument("--model goes with --pipeline or --profile".into()));
            }
            if pipeline {
                let pair = match pair.as_deref() {
                    None => None,
                    Some([a, b]) => Some([a.clone(), b.clone()]),
                    Some(_) => return Err(man::Error::Argument("--pair takes two images, A,B".into())),
                };
                let options = man::bench::pipeline::PipelineOptions {
                    model,
                    images,
                    pair,
                    keypoints: pipeline_keypoints,
                    detector,
                    repeats,
                    threads,
                    runtimes,
                    memory: None,
                };
                let report = man::bench::pipeline::run(&options, &progress)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report).expect("serialisable"));
                } else {
                    print!("{}", man::bench::pipeline::table(&report));
                }
                return Ok(());
            }
            let options = man::bench::BenchOptions {
                presets,
                keypoints,
                images,
                iterations: sinkhorn_iters,
                repeats,
                threads,
                runtimes,
                alike: alike.into_iter().filter(|v| v != "none").collect(),
                backbones_only,
                model,
                memory: None,
            };
            if profile {
                let profiles = man::bench::profile(&options, &progress)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&profiles).expect("serialisable"));
                } else {
                    print!("{}", man::bench::profile_table(&profiles));
                }
                return Ok(());
            }
            let report = man::bench::run(&options, &progress)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).expect("serialisable"));
            } else {
                print!("{}", man::bench::table(&report));
            }
        }
        Command::Eval { pairs, images, max_pairs, common } => {
            let file = pairs;
            let mut pairs = read_pairs(&file)?;
            pairs.truncate(max_pairs.unwrap_or(usize::MAX));
            if pairs.is_empty() {
                return Err(man::Error::data(file.display(), "no pairs to evaluate (an empty file, or --max-pairs 0)"));
            }
            evaluate(&common, false, |report, matcher| {
                let results = evaluate_pose(matcher, &pairs, &images)?;
                report.add(summarize_pose(&matcher.name, &results), &results);
                Ok(())
            })?;
        }
        Command::EvalHomography { dirs, common } => {
            evaluate(&common, true, |report, matcher| {
                let results = evaluate_homography(matcher, &dirs)?;
                report.add(summarize_homography(&matcher.name, &results), &results);
                Ok(())
            })?;
        }
        Command::Train { config, steps, out, resume, minutes } => {
            train(&config, steps as usize, &out, resume, minutes)?
        }
        Command::Generate { config, pairs, views, homographic, wide, seed, out } => {
            let path = config;
            let config = TrainConfig::load(&path)?;
            let params = SceneParams { width: config.image_width, height: config.image_height };
            // A frozen-γ config trains on photographs, not scenes: its scenes are textured
            // with its validation photographs, which training never sees.
            let validation_photos = config.frozen.as_ref().map(man::train::frozen::validation_photos).transpose()?;
            if homographic {
                let photos = validation_photos.ok_or_else(|| {
                    man::Error::config(path.display(), "--homographic draws from a frozen-γ config's photographs")
                })?;
                let params = PhotoPairParams::new(config.image_width, config.image_height);
                write_homographic(&out, &photos, &params, seed, pairs)?;
                println!("wrote {pairs} homographic pairs to {} (NNNN/img1, img2, H1to2p)", out.display());
                return Ok(());
            }
            let textures = match validation_photos {
                Some(photos) => {
                    TexturePool::new(photos.iter().map(|p| p.gray().into_owned()).collect(), 0, config.seed)
                }
                None => config.texture_pool()?,
            };
            match views {
                Some(views) => {
                    write_views(&out, &params, &textures, seed, views)?;
                    println!("wrote {views} views of one scene to {} (images/, cameras.json)", out.display());
                }
                None => {
                    let motion = if wide { Motion::Wide } else { Motion::Small };
                    write_holdout(&out, &params, &textures, seed, pairs, motion)?;
                    println!("wrote {pairs} pairs to {} (pairs.txt, images/)", out.display());
                }
            }
        }
        Command::Inspect { file } => {
            let bytes = std::fs::read(&file).map_err(|e| man::Error::io(&file, e))?;
            print!("{}", inspect::summarize(&bytes, &file.display().to_string())?);
        }
    }
    Ok(())
}

/// Pixels within which a match counts as correct under a ground-truth homography.
const CORRECT_PX: f64 = 3.0;

fn match_images(args: MatchArgs) -> man::Result<()> {
    let source = match (&args.model, &args.onnx) {
        (Some(dir), _) => ModelSource::Dir(dir),
        (None, Some(file)) => ModelSource::Onnx(file),
        (None, None) => ModelSource::Default,
    };
    // Every output is checked before the work: none may destroy an input or another output.
    let model_files: Vec<PathBuf> = match (&args.model, &args.onnx) {
        (Some(dir), _) => vec![dir.join(man::weights::WEIGHTS_FILE), dir.join(man::weights::CONFIG_FILE)],
        (None, Some(file)) => vec![file.clone()],
        (None, None) => Vec::new(),
    };
    let inputs: Vec<&std::path::Path> = [Some(&args.image0), Some(&args.image1)]
        .into_iter()
        .chain([&args.keypoints0, &args.keypoints1, &args.homography].map(Option::as_ref))
        .flatten()
        .chain(&model_files)
        .map(PathBuf::as_path)
        .collect();
    let outputs: Vec<(&str, &std::path::Path)> =
        [("-o", &args.out), ("--viz", &args.viz)].into_iter().filter_map(|(w, p)| Some((w, p.as_deref()?))).collect();
    check_outputs(&inputs, &outputs)?;
    if let Some(out) = &args.out {
        man::pipeline::MatchReport::is_npz(out)?;
    }
    if let Some(viz) = &args.viz {
        man::vision::viz::check_png_path(viz)?;
    }
    let p = &args.pipeline;
    let mut model = load_pair_graphs(source, p.runtime, p.threads, p.match_threshold)?;
    model.set_limits(p.limits());
    let keypoints = match (&args.keypoints0, &args.keypoints1) {
        (Some(k0), Some(k1)) => KeypointSource::Given([Given::File(k0), Given::File(k1)]),
        _ => args.pipeline.detector().resolve(&source, p.runtime, p.threads)?,
    };
    let (report, images) = match_files(&model, [&args.image0, &args.image1], &keypoints, args.pipeline.resize)?;
    let pairs: Vec<([f32; 2], [f32; 2])> =
        report.matches.iter().map(|&[i, j]| (report.keypoints0[i], report.keypoints1[j])).collect();
    let correct = match &args.homography {
        Some(path) => Some(Homography::read(path)?.correct(&pairs, CORRECT_PX)),
        None => None,
    };
    if let Some(out) = &args.out {
        report.write(out)?;
    }
    if let Some(path) = &args.viz {
        let matches: Vec<(usize, usize)> = report.matches.iter().map(|&[i, j]| (i, j)).collect();
        let colouring = match &correct {
            Some(c) => Colouring::Correctness(c),
            None => Colouring::Confidence(&report.scores),
        };
        let kp = [report.keypoints0.as_slice(), report.keypoints1.as_slice()];
        save_png(&render([&images[0], &images[1]], kp, &matches, colouring), path)?;
    }
    let t = &report.timings;
    print!(
        "{} keypoints / {} keypoints, {} matches",
        report.keypoints0.len(),
        report.keypoints1.len(),
        report.matches.len()
    );
    if let Some(c) = &correct {
        let good = c.iter().filter(|&&ok| ok).count();
        print!(", {good} correct within {CORRECT_PX} px");
    }
    println!(
        " ({}: load {:.0} ms, keypoints {:.0} ms, match {:.0} ms)",
        args.pipeline.runtime, t.load_ms, t.keypoints_ms, t.match_ms
    );
    Ok(())
}

/// Steps between progress lines when no terminal shows the bar.
const LOG_EVERY: usize = 25;

fn train(
    config: &std::path::Path,
    steps: usize,
    out: &std::path::Path,
    resume: bool,
    minutes: Option<f64>,
) -> man::Result<()> {
    let mut trainer = Trainer::open(TrainConfig::load(config)?, out, resume)?;
    let started = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new(steps as u64).with_position(trainer.history.step as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}")
            .expect("a valid template"),
    );
    trainer.run(steps, out, |event| match event {
        Event::Step(r) => {
            let aux = |name: &str, v: Option<f64>| v.map_or(String::new(), |v| format!(" {name} {v:.3}"));
            let message = format!(
                "loss {:.3} match {:.3}{}{}{} lr {:.1e} {:.2} pairs/s",
                r.loss,
                r.matching,
                aux("ove", r.overlap),
                aux("dee", r.depth),
                aux("desc", r.descriptor),
                r.learning_rate,
                r.pairs_per_second
            );
            // Without a terminal (a background run into a log) the bar is hidden: print lines.
            if bar.is_hidden() && r.step % LOG_EVERY == 0 {
                eprintln!("step {}/{}: {message}", r.step, r.total_steps);
            }
            bar.set_message(message);
            bar.set_position(r.step as u64);
            match minutes {
                Some(limit) if started.elapsed().as_secs_f64() > 60.0 * limit => ControlFlow::Break(()),
                _ => ControlFlow::Continue(()),
            }
        }
        Event::Validation(v) => {
            bar.suspend(|| {
                eprintln!(
                    "step {}: validation loss {:.3} (L_match {:.3}), precision {:.3}, recall {:.3}",
                    v.step, v.loss, v.matching, v.precision, v.recall
                )
            });
            ControlFlow::Continue(())
        }
        Event::Checkpoint(path) => {
            let step = bar.position(); // not inside `suspend`, which holds the bar's lock
            bar.suspend(|| eprintln!("step {step}: checkpoint {}", path.display()));
            ControlFlow::Continue(())
        }
    })?;
    bar.finish();
    trainer.save_model(out)?;
    println!("wrote {} (step {}, {:.0} s)", out.display(), trainer.history.step, trainer.history.elapsed_seconds);
    Ok(())
}

/// Runs `run` once per matcher, prints the table and writes the JSON report.
fn evaluate(
    args: &EvalArgs,
    homography: bool,
    run: impl Fn(&mut Report, &PairMatcher) -> man::Result<()>,
) -> man::Result<()> {
    let mut report = Report::default();
    for &kind in &args.matcher {
        let source = match &args.model {
            Some(dir) => ModelSource::Dir(dir),
            None => ModelSource::Default,
        };
        let p = &args.pipeline;
        let mut matcher =
            PairMatcher::new(kind, source, p.runtime, p.threads, p.detector(), p.resize, p.match_threshold)?
                .with_limits(p.limits());
        if let Some(dir) = &args.keypoints_from {
            matcher = matcher.with_keypoints_from(dir)?;
        }
        run(&mut report, &matcher)?;
    }
    for dir in &args.matches {
        run(&mut report, &PairMatcher::from_files(dir)?)?;
    }
    print!("{}", table(&report.summaries, homography));
    if let Some(path) = &args.out {
        report.write(path)?;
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
