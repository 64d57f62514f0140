//! Match extraction per arm (mutual argmax + threshold) and the intersection of the arms
//! (design §3).

use super::builder::{Attr, Elem, GraphBuilder, Value};

/// Matches of one side: indices (−1 = unmatched) and scores (0 when unmatched).
pub struct Matches {
    pub matches0: Value,
    pub matches1: Value,
    pub scores0: Value,
    pub scores1: Value,
}

/// P's keypoint block [A, M, N] → per-arm matches [A, M], [A, N].
pub fn mutual_matches(g: &mut GraphBuilder, inner: &Value) -> Matches {
    let threshold = g.weights().config.match_threshold;
    g.scoped("matcher", |g| {
        let inner_t = g.transpose(inner, &[0, 2, 1]); // [A, N, M]
        let max0 = g.reduce("ReduceMax", inner, &[2], false);
        let last = vec![("axis", Attr::Int(2)), ("keepdims", Attr::Int(0))];
        let indices0 = g.op("ArgMax", &[inner], last);
        let last = vec![("axis", Attr::Int(2)), ("keepdims", Attr::Int(0))];
        let indices1 = g.op("ArgMax", &[&inner_t], last);

        let mutual0 = is_mutual(g, &indices0, &indices1);
        let mutual1 = is_mutual(g, &indices1, &indices0);
        let scores0 = g.unary("Exp", &max0);
        let th = g.scalar(threshold);
        let confident = g.op("Greater", &[&scores0, &th], vec![]);
        let confident = g.cast(&confident, Elem::F32);
        let valid0 = g.mul(&mutual0, &confident);
        let valid0_back = g.op("GatherElements", &[&valid0, &indices1], vec![("axis", Attr::Int(1))]);
        let valid1 = g.mul(&mutual1, &valid0_back);
        let scores0_back = g.op("GatherElements", &[&scores0, &indices1], vec![("axis", Attr::Int(1))]);
        Matches {
            matches0: keep_or_unmatched(g, &valid0, &indices0),
            matches1: keep_or_unmatched(g, &valid1, &indices1),
            scores0: g.mul(&scores0, &valid0),
            scores1: g.mul(&scores0_back, &valid1),
        }
    })
}

/// 1.0 where `there[a, there_back[a, i]] == i`, as float [A, K].
fn is_mutual(g: &mut GraphBuilder, there: &Value, back: &Value) -> Value {
    let round_trip = g.op("GatherElements", &[back, there], vec![("axis", Attr::Int(1))]);
    let round_trip = g.cast(&round_trip, Elem::F32);
    // arange(K) as float [1, K], via CumSum (Range with a data-derived limit is not portable).
    let k = g.dims(there, 1, 2);
    let one_i = g.const_i64(&[1]);
    let shape = g.concat(&[&one_i, &k], 0);
    let one = g.scalar(1.0);
    let ones = g.expand(&one, &shape);
    let axis = g.scalar_i64(1);
    let counts = g.op("CumSum", &[&ones, &axis], vec![]);
    let arange = g.sub(&counts, &one);
    let same = g.op("Equal", &[&round_trip, &arange], vec![]);
    g.cast(&same, Elem::F32)
}

fn keep_or_unmatched(g: &mut GraphBuilder, keep: &Value, indices: &Value) -> Value {
    let half = g.scalar(0.5);
    let cond = g.op("Greater", &[keep, &half], vec![]);
    let unmatched = g.const_i64(&[-1]);
    g.op("Where", &[&cond, indices, &unmatched], vec![])
}

/// Keeps i↔j only where every arm keeps it, with the minimum of the arms' scores → [1, M], [1, N].
pub fn intersect(g: &mut GraphBuilder, arms: &Matches) -> Matches {
    g.scoped("intersection", |g| {
        let (m0, s0) = intersect_side(g, &arms.matches0, &arms.scores0);
        let (m1, s1) = intersect_side(g, &arms.matches1, &arms.scores1);
        Matches { matches0: m0, matches1: m1, scores0: s0, scores1: s1 }
    })
}

fn intersect_side(g: &mut GraphBuilder, matches: &Value, scores: &Value) -> (Value, Value) {
    let as_float = g.cast(matches, Elem::F32);
    let lowest = g.reduce("ReduceMin", &as_float, &[0], true);
    let highest = g.reduce("ReduceMax", &as_float, &[0], true);
    let agree = g.op("Equal", &[&lowest, &highest], vec![]);
    let zero = g.scalar(0.0);
    let matched = g.op("GreaterOrEqual", &[&lowest, &zero], vec![]);
    let keep = g.op("And", &[&agree, &matched], vec![]);
    let index = g.cast(&lowest, Elem::I64);
    let unmatched = g.const_i64(&[-1]);
    let min_score = g.reduce("ReduceMin", scores, &[0], true);
    (g.op("Where", &[&keep, &index, &unmatched], vec![]), g.op("Where", &[&keep, &min_score, &zero], vec![]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::graph::builder::testing::{close, run};
    use crate::weights::Weights;

    /// Three arms on M = N = 2 with threshold 0.5: 0↔0 is mutual and above it in every arm;
    /// 1↔1 is mutual everywhere but falls below it in the second arm, so the intersection
    /// keeps only 0↔0, scored by the arms' minimum 0.55.
    #[test]
    fn mutual_matches_above_threshold_in_every_arm_survive() {
        let mut weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
        weights.set_match_threshold(0.5).unwrap();
        let arms = [[[0.7, 0.1], [0.1, 0.6]], [[0.8, 0.1], [0.1, 0.4]], [[0.55, 0.2], [0.1, 0.9]]];
        let p: Vec<f32> = arms.iter().flatten().flatten().map(|&x: &f32| x.ln()).collect();
        let out = run(&weights, &[("p", &[3, 2, 2], &p)], |g, x| {
            let per_arm = mutual_matches(g, &x[0]);
            let m = intersect(g, &per_arm);
            vec![(m.matches0, 1), (m.matches1, 1), (m.scores0, 1), (m.scores1, 1)]
        });
        assert_eq!(out[0].1, vec![0.0, -1.0], "matches0");
        assert_eq!(out[1].1, vec![0.0, -1.0], "matches1");
        assert!(close(&out[2].1, &[0.55, 0.0], 1e-6), "scores0 {:?}", out[2].1);
        assert!(close(&out[3].1, &[0.55, 0.0], 1e-6), "scores1 {:?}", out[3].1);
    }
}
