//! Match extraction per arm (mutual argmax + threshold) and the intersection of the arms
//! (SPEC §3), on the log assignment copied to the host.

use crate::matches::Matches;

/// One arm's log assignment, row-major (M+1)×(N+1) → its mutual matches above `threshold`.
pub fn mutual_matches(p: &[f32], m: usize, n: usize, threshold: f32) -> Matches {
    let at = |i: usize, j: usize| p[i * (n + 1) + j];
    // First index of the maximum, as ONNX ArgMax (select_last_index = 0).
    let argmax = |len: usize, value: &dyn Fn(usize) -> f32| {
        (1..len).fold(0, |best, k| if value(k) > value(best) { k } else { best })
    };
    let best0: Vec<usize> = (0..m).map(|i| argmax(n, &|j| at(i, j))).collect();
    let best1: Vec<usize> = (0..n).map(|j| argmax(m, &|i| at(i, j))).collect();
    let score0: Vec<f32> = (0..m).map(|i| at(i, best0[i]).exp()).collect();
    let valid0: Vec<bool> = (0..m).map(|i| best1[best0[i]] == i && score0[i] > threshold).collect();
    let valid1: Vec<bool> = (0..n).map(|j| best0[best1[j]] == j && valid0[best1[j]]).collect();
    let pick = |valid: &[bool], best: &[usize]| -> Vec<i64> {
        valid.iter().zip(best).map(|(&ok, &k)| if ok { k as i64 } else { -1 }).collect()
    };
    Matches {
        matches0: pick(&valid0, &best0),
        matches1: pick(&valid1, &best1),
        scores0: (0..m).map(|i| if valid0[i] { score0[i] } else { 0.0 }).collect(),
        scores1: (0..n).map(|j| if valid1[j] { score0[best1[j]] } else { 0.0 }).collect(),
    }
}

/// Keeps i↔j only where every arm keeps it, scored by the minimum of the arms' scores.
pub fn intersect(arms: &[Matches]) -> Matches {
    let side = |matches: &dyn Fn(&Matches) -> &Vec<i64>, scores: &dyn Fn(&Matches) -> &Vec<f32>| {
        let first = matches(&arms[0]);
        let kept: Vec<bool> =
            (0..first.len()).map(|i| first[i] >= 0 && arms.iter().all(|arm| matches(arm)[i] == first[i])).collect();
        let indices = kept.iter().zip(first).map(|(&k, &j)| if k { j } else { -1 }).collect();
        let min_scores = kept
            .iter()
            .enumerate()
            .map(|(i, &k)| if k { arms.iter().map(|a| scores(a)[i]).fold(f32::INFINITY, f32::min) } else { 0.0 })
            .collect();
        (indices, min_scores)
    };
    let (matches0, scores0) = side(&|a| &a.matches0, &|a| &a.scores0);
    let (matches1, scores1) = side(&|a| &a.matches1, &|a| &a.scores1);
    Matches { matches0, matches1, scores0, scores1 }
}
