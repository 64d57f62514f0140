//! Match extraction per arm (mutual argmax + threshold) and the intersection of the arms
//! (design §3), on the log assignment copied to the host.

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

#[cfg(test)]
mod tests {
    use super::*;

    /// The case of the graph's test: with threshold 0.5, 1↔1 falls below it in the second
    /// arm, so only 0↔0 survives, scored by the arms' minimum 0.55.
    #[test]
    fn mutual_matches_above_threshold_in_every_arm_survive() {
        let arms = [[[0.7f32, 0.1], [0.1, 0.6]], [[0.8, 0.1], [0.1, 0.4]], [[0.55, 0.2], [0.1, 0.9]]];
        let per_arm: Vec<Matches> = arms
            .iter()
            .map(|arm| {
                let p: Vec<f32> = (0..9)
                    .map(|k| if k / 3 < 2 && k % 3 < 2 { arm[k / 3][k % 3] } else { 0.01 })
                    .map(f32::ln)
                    .collect();
                mutual_matches(&p, 2, 2, 0.5)
            })
            .collect();
        assert_eq!(per_arm[1].matches0, vec![0, -1], "0.4 is below the threshold");
        let m = intersect(&per_arm);
        assert_eq!((m.matches0, m.matches1), (vec![0, -1], vec![0, -1]));
        assert!((m.scores0[0] - 0.55).abs() < 1e-6 && m.scores0[1] == 0.0);
    }

    #[test]
    fn a_row_maximum_that_is_not_a_column_maximum_is_no_match() {
        // Row 0 prefers column 0, but column 0 prefers row 1.
        let p: Vec<f32> = [0.6, 0.5, 0.01, 0.9, 0.3, 0.01, 0.01, 0.01, 0.01].iter().map(|v: &f32| v.ln()).collect();
        let m = mutual_matches(&p, 2, 2, 0.2);
        assert_eq!((m.matches0, m.matches1), (vec![-1, 0], vec![1, -1]));
    }
}
