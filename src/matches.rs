//! The result of matching one pair, as every engine (eager, tract, onnxruntime) returns it.

/// Matches of both sides: `matches0[i]` is the index in image 1 matched to keypoint i of
/// image 0, or −1; `scores0[i]` its confidence, 0 when unmatched. Likewise for side 1.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Matches {
    pub matches0: Vec<i64>,
    pub matches1: Vec<i64>,
    pub scores0: Vec<f32>,
    pub scores1: Vec<f32>,
}

impl Matches {
    /// No keypoint matched: the correct answer when either side has no keypoints.
    pub fn unmatched(m: usize, n: usize) -> Self {
        Self { matches0: vec![-1; m], matches1: vec![-1; n], scores0: vec![0.0; m], scores1: vec![0.0; n] }
    }

    /// The matched pairs (i, j) with their scores, in order of i.
    pub fn pairs(&self) -> Vec<(usize, usize, f32)> {
        self.matches0
            .iter()
            .enumerate()
            .filter(|(_, &j)| j >= 0)
            .map(|(i, &j)| (i, j as usize, self.scores0[i]))
            .collect()
    }
}
