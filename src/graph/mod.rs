//! ONNX emission of the MAN graph: a generic builder and one module per design §3 component,
//! in the spec's order, assembled by `man`.

pub mod builder;

pub mod aliked;
pub mod arms;
pub mod aux;
pub mod backbone;
pub mod gnn;
pub mod kenc;
pub mod matcher;
pub mod sampler;
pub mod sinkhorn;

pub mod flops;
pub mod inspect;
pub mod man;

pub use man::{build_graph, encode, ExportOptions, GraphKind};

use std::path::Path;

use crate::error::Result;
use crate::output::{check_outputs, write_atomic};
use crate::weights::{load_model_dir, CONFIG_FILE, WEIGHTS_FILE};

/// `man export`: the graph `options` asks for of the model in `dir`, with `match_threshold`
/// built in (the model's when `None`), written atomically to `out`; returns its size in bytes.
pub fn export_model_dir(
    dir: &Path,
    match_threshold: Option<f32>,
    options: &ExportOptions,
    out: &Path,
) -> Result<usize> {
    check_outputs(&[&dir.join(WEIGHTS_FILE), &dir.join(CONFIG_FILE)], &[("-o", out)])?;
    let mut weights = load_model_dir(dir)?;
    if let Some(threshold) = match_threshold {
        weights.set_match_threshold(threshold)?;
    }
    let bytes = encode(&build_graph(&weights, options)?);
    write_atomic(out, &bytes)?;
    Ok(bytes.len())
}
