//! The `man` command line: parses, calls the library, prints.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use man::config::{ModelConfig, PRESETS};
use man::error::write_atomic;
use man::graph::builder::DEFAULT_OPSET;
use man::graph::{build_graph, encode, inspect, ExportOptions, GraphKind};
use man::weights::{load_model_dir, save_model_dir, Weights};

#[derive(Parser)]
#[command(
    name = "man",
    version,
    about = "MAN: detector-oblivious multi-arm keypoint matching"
)]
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
        Command::Init {
            preset,
            config,
            seed,
            out,
        } => {
            let (config, source) = match (preset, config) {
                (Some(name), None) => (ModelConfig::preset(&name)?, format!("preset `{name}`")),
                (None, Some(path)) => {
                    let text =
                        std::fs::read_to_string(&path).map_err(|e| man::Error::io(&path, e))?;
                    let config = ModelConfig::from_json(&text)
                        .map_err(|e| man::Error::Config(format!("{}: {e}", path.display())))?;
                    (config, format!("config `{}`", path.display()))
                }
                _ => {
                    return Err(man::Error::Input(
                        "give --preset NAME or --config FILE".into(),
                    ))
                }
            };
            let weights = Weights::init(&config, seed)?;
            let card = man::weights::random_init_card(&weights, &source, seed);
            save_model_dir(&out, &weights, &card)?;
            println!(
                "wrote {} ({} parameters, {source}, seed {seed})",
                out.display(),
                weights.parameter_count()
            );
        }
        Command::Export {
            model,
            graph,
            opset,
            sinkhorn_iters,
            with_log_assignment,
            with_aux,
            out,
        } => {
            let weights = load_model_dir(&model)?;
            let options = ExportOptions {
                graph,
                opset,
                sinkhorn_iterations: sinkhorn_iters,
                with_log_assignment,
                with_aux,
            };
            let bytes = encode(&build_graph(&weights, &options)?);
            write_atomic(&out, &bytes)?;
            println!(
                "wrote {} ({} graph, opset {opset}, {} bytes)",
                out.display(),
                graph.name(),
                bytes.len()
            );
        }
        Command::Inspect { file } => {
            let bytes = std::fs::read(&file).map_err(|e| man::Error::io(&file, e))?;
            print!(
                "{}",
                inspect::summarize(&bytes, &file.display().to_string())?
            );
        }
    }
    Ok(())
}
