//! Evaluation results per pair, their summary in the shape of the paper's tables, and JSON.

use serde::Serialize;

use crate::geometry::metrics::{accuracy_at, homography_auc, matching_score, pose_auc, POSE_AUC_THRESHOLDS};

#[derive(Clone, Debug, Serialize)]
pub struct PoseResult {
    pub pair: String,
    pub keypoints: [usize; 2],
    pub matches: usize,
    /// Matches with epipolar error below 5·10⁻⁴.
    pub correct: usize,
    /// max(rotation error, translation angle), infinite when no pose was found.
    #[serde(serialize_with = "finite_or_null")]
    pub pose_error_deg: f64,
    pub ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct HomographyResult {
    pub pair: String,
    pub keypoints: [usize; 2],
    pub matches: usize,
    /// Matches within 3 px of the ground-truth homography.
    pub correct: usize,
    /// Mean corner error of the estimate, infinite when none was found.
    #[serde(serialize_with = "finite_or_null")]
    pub corner_error_px: f64,
    pub ms: f64,
}

fn finite_or_null<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    if v.is_finite() {
        s.serialize_f64(*v)
    } else {
        s.serialize_none()
    }
}

/// One row of a table: a matcher's scores over all pairs, in percent where the paper uses them.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub matcher: String,
    pub pairs: usize,
    /// Pose: AUC@5/10/20°. Homography: AUC@1/3/5 px.
    pub auc: Vec<f64>,
    /// Homography only: accuracy (corner error ≤ t) at 1/3/5 px.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub accuracy: Vec<f64>,
    /// Precision P: mean share of correct matches.
    pub precision: f64,
    /// Matching score M: mean of correct matches / keypoints of image A.
    pub matching_score: f64,
    pub mean_matches: f64,
    pub ms_per_pair: f64,
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// Per-pair figures shared by both protocols: (matches, correct, keypoints of A, ms).
fn common(matcher: &str, rows: &[(usize, usize, usize, f64)], auc: Vec<f64>, accuracy: Vec<f64>) -> Summary {
    let share = |c: usize, n: usize| if n == 0 { 0.0 } else { c as f64 / n as f64 };
    Summary {
        matcher: matcher.to_string(),
        pairs: rows.len(),
        auc: auc.into_iter().map(|a| 100.0 * a).collect(),
        accuracy: accuracy.into_iter().map(|a| 100.0 * a).collect(),
        precision: 100.0 * mean(rows.iter().map(|r| share(r.1, r.0))),
        matching_score: 100.0 * mean(rows.iter().map(|r| matching_score(r.1, r.2))),
        mean_matches: mean(rows.iter().map(|r| r.0 as f64)),
        ms_per_pair: mean(rows.iter().map(|r| r.3)),
    }
}

pub fn summarize_pose(matcher: &str, results: &[PoseResult]) -> Summary {
    let errors: Vec<f64> = results.iter().map(|r| r.pose_error_deg).collect();
    let rows: Vec<_> = results.iter().map(|r| (r.matches, r.correct, r.keypoints[0], r.ms)).collect();
    common(matcher, &rows, pose_auc(&errors, &POSE_AUC_THRESHOLDS), Vec::new())
}

pub fn summarize_homography(matcher: &str, results: &[HomographyResult]) -> Summary {
    let errors: Vec<f64> = results.iter().map(|r| r.corner_error_px).collect();
    let rows: Vec<_> = results.iter().map(|r| (r.matches, r.correct, r.keypoints[0], r.ms)).collect();
    let accuracy = [1.0, 3.0, 5.0].iter().map(|&t| accuracy_at(&errors, t)).collect();
    common(matcher, &rows, homography_auc(&errors), accuracy)
}

/// The summaries and per-pair results of an evaluation run, one entry per matcher.
#[derive(Debug, Default, Serialize)]
pub struct Report {
    pub summaries: Vec<Summary>,
    /// Per-pair results by matcher name.
    pub pairs: std::collections::BTreeMap<String, serde_json::Value>,
}

impl Report {
    pub fn add(&mut self, summary: Summary, results: &impl Serialize) {
        self.pairs.insert(summary.matcher.clone(), serde_json::to_value(results).expect("results serialise"));
        self.summaries.push(summary);
    }

    /// Writes the report as JSON, atomically.
    pub fn write(&self, path: &std::path::Path) -> crate::error::Result<()> {
        crate::output::write_atomic(path, serde_json::to_string_pretty(self).expect("serialisable").as_bytes())
    }
}

/// The table, shaped like the paper's.
pub fn table(summaries: &[Summary], homography: bool) -> String {
    let mut out = String::new();
    let head = if homography {
        "matcher      pairs  acc@1  acc@3  acc@5  AUC@1  AUC@3  AUC@5      P      M  matches  ms/pair"
    } else {
        "matcher      pairs  AUC@5 AUC@10 AUC@20      P      M  matches  ms/pair"
    };
    out.push_str(head);
    out.push('\n');
    for s in summaries {
        let mut row = format!("{:<12} {:>5}", s.matcher, s.pairs);
        for v in s.accuracy.iter().chain(&s.auc) {
            row.push_str(&format!(" {v:>6.2}"));
        }
        row.push_str(&format!(
            " {:>6.2} {:>6.2} {:>8.1} {:>8.1}",
            s.precision, s.matching_score, s.mean_matches, s.ms_per_pair
        ));
        out.push_str(&row);
        out.push('\n');
    }
    out
}
