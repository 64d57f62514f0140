//! Runtimes for the exported graphs: tract (pure Rust, the default) and onnxruntime.

pub mod tract;

use std::collections::BTreeMap;

use crate::matches::Matches;

/// What a graph run returns beyond the matches, when the graph was exported with it.
#[derive(Clone, Debug, Default)]
pub struct GraphOutputs {
    pub matches: Matches,
    /// [1, arms, M+1, N+1] and its values, with `--with-log-assignment`.
    pub log_assignment: Option<(Vec<usize>, Vec<f32>)>,
    /// Auxiliary head probabilities by output name, with `--with-aux`.
    pub aux: BTreeMap<String, Vec<f32>>,
}
