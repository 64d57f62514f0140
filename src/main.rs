//! The `man` command line: parses, calls the library, prints.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use man::config::{ModelConfig, PRESETS};
use man::error::write_atomic;
use man::geometry::homography::Homography;
use man::graph::builder::DEFAULT_OPSET;
use man::graph::{build_graph, encode, inspect, ExportOptions, GraphKind};
use man::pipeline::{load_model, match_files, KeypointSource, ModelSource};
use man::runtime::RuntimeKind;
use man::vision::detect::Detector;
use man::vision::viz::{render, save_png, Colouring};
use man::weights::{load_model_dir, save_model_dir, Weights};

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
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output model directory.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Export a graph of a model as ONNX.
    Export {
        model: PathBuf,
        #[arg(long, value_enum, default_value_t = GraphKind::Full)]
        graph: GraphKind,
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
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Summarise an ONNX file: inputs, outputs, opset, nodes, parameters, embedded config.
    Inspect { file: PathBuf },
    /// Match two images: keypoints from a built-in detector or from files, then MAN.
    Match(MatchArgs),
}

#[derive(clap::Args)]
struct MatchArgs {
    image0: PathBuf,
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
    #[arg(long, requires = "keypoints0")]
    keypoints1: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Detector::Harris)]
    detector: Detector,
    #[arg(long, default_value_t = 1024)]
    max_keypoints: usize,
    /// Resize so the longest side is this many pixels (the paper: 1600 outdoors, 640 indoors).
    #[arg(long)]
    resize: Option<usize>,
    #[arg(long, value_enum, default_value_t = RuntimeKind::Tract)]
    runtime: RuntimeKind,
    #[arg(long, default_value_t = 2)]
    threads: usize,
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

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> man::Result<()> {
    match cli.command {
        Command::Init { preset, config, seed, out } => {
            let (config, source) = match (preset, config) {
                (Some(name), None) => (ModelConfig::preset(&name)?, format!("preset `{name}`")),
                (None, Some(path)) => {
                    let text = std::fs::read_to_string(&path).map_err(|e| man::Error::io(&path, e))?;
                    let config = ModelConfig::from_json(&text)
                        .map_err(|e| man::Error::Config(format!("{}: {e}", path.display())))?;
                    (config, format!("config `{}`", path.display()))
                }
                _ => return Err(man::Error::Input("give --preset NAME or --config FILE".into())),
            };
            let weights = Weights::init(&config, seed)?;
            let card = man::weights::random_init_card(&weights, &source, seed);
            save_model_dir(&out, &weights, &card)?;
            println!("wrote {} ({} parameters, {source}, seed {seed})", out.display(), weights.parameter_count());
        }
        Command::Export { model, graph, opset, sinkhorn_iters, with_log_assignment, with_aux, out } => {
            let weights = load_model_dir(&model)?;
            let options =
                ExportOptions { graph, opset, sinkhorn_iterations: sinkhorn_iters, with_log_assignment, with_aux };
            let bytes = encode(&build_graph(&weights, &options)?);
            write_atomic(&out, &bytes)?;
            println!("wrote {} ({} graph, opset {opset}, {} bytes)", out.display(), graph.name(), bytes.len());
        }
        Command::Match(args) => match_images(args)?,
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
    let model = load_model(source, args.runtime, args.threads)?;
    let keypoints = match (&args.keypoints0, &args.keypoints1) {
        (Some(k0), Some(k1)) => KeypointSource::Files([k0, k1]),
        _ => KeypointSource::Detector { detector: args.detector, max_keypoints: args.max_keypoints },
    };
    let (report, images) = match_files(&model, [&args.image0, &args.image1], &keypoints, args.resize)?;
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
        " ({:?}: load {:.0} ms, keypoints {:.0} ms, match {:.0} ms)",
        args.runtime, t.load_ms, t.keypoints_ms, t.match_ms
    );
    Ok(())
}
