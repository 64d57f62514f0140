//! The paper's evaluation protocol (design §7): relative pose on pairs files, homography
//! accuracy on Oxford/HPatches folders, for MAN and the nearest-neighbour baselines.

pub mod baselines;
pub mod pairs;
pub mod report;
pub mod run;

use crate::choice::named_choices;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum MatcherKind {
    /// MAN (the model's full graph).
    Man,
    /// Mutual nearest neighbours on the model's own descriptors.
    NnMutual,
    /// Mutual nearest neighbours with Lowe's ratio test (0.8).
    NnRatio,
}

named_choices!(MatcherKind, "matcher", { Man => "man", NnMutual => "nn-mutual", NnRatio => "nn-ratio" });
