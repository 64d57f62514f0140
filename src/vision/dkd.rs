//! DKD, ALIKED's keypoints from its score map (design §3b): non-maximum suppression, the
//! best positions, a soft-argmax refinement of each and its score there, as ALIKED's
//! `DKD` module computes them. Also ALIKED's keypoint coordinate conversions, in the f32
//! arithmetic ALIKED does them in, since a truncation of their result picks SDDH's patch.

use crate::error::{Error, Result};

/// Radius of the suppression window (5×5), of the ignored border and of the refinement patch.
pub const DKD_RADIUS: usize = 2;
/// Temperature of the refinement's softmax over the raw scores.
pub const DKD_TEMPERATURE: f64 = 0.1;
/// ALIKED's own detection threshold (its `scores_th`): `--detector aliked` keeps the maxima
/// above it, at most `--max-keypoints` of them.
pub const DKD_THRESHOLD: f32 = 0.2;

/// A pixel coordinate in [−1, 1] as ALIKED normalises it: x / last · 2 − 1, where `last` is
/// W − 1 for x and H − 1 for y (align_corners).
pub fn to_unit(x: f32, last: f32) -> f32 {
    x / last * 2.0 - 1.0
}

/// A [−1, 1] coordinate back in pixels as SDDH computes it: (k / 2 + 0.5) · last.
pub fn from_unit(k: f32, last: f32) -> f32 {
    (k / 2.0 + 0.5) * last
}

/// A pixel coordinate after ALIKED's normalisation and SDDH's denormalisation.
pub fn round_trip(x: f32, last: f32) -> f32 {
    from_unit(to_unit(x, last), last)
}

/// The source position grid_sample (align_corners) reads for a pixel position p that was
/// normalised as ALIKED normalises it: (2p / last − 1 + 1) / 2 · last.
pub fn grid_position(p: f32, last: f32) -> f32 {
    (to_unit(p, last) + 1.0) / 2.0 * last
}

/// A DKD keypoint: (x, y) in pixels, (0, 0) the centre of the top-left pixel, and its score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoredKeypoint {
    pub position: [f32; 2],
    pub score: f32,
}

/// DKD on a score map [H, W] (row-major). With `threshold` None, the `max_keypoints` best
/// positions of the suppressed map (ties by raster index; if it has fewer maxima, positions
/// of score 0 fill up the count, as ALIKED's top-k does). With `Some(t)`, the maxima above t
/// (t ≤ 0 or none above it: above the map's mean) in raster order, or the `max_keypoints`
/// best of them, best first, if there are more.
pub fn dkd_keypoints(
    score: &[f32],
    (w, h): (usize, usize),
    max_keypoints: usize,
    threshold: Option<f32>,
) -> Result<Vec<ScoredKeypoint>> {
    if max_keypoints == 0 {
        return Err(Error::Argument("max_keypoints must be positive".into()));
    }
    if score.len() != w * h || score.is_empty() {
        return Err(Error::Argument(format!("a score map of {} values is not a non-empty {w}x{h}", score.len())));
    }
    let mut nms = suppress(score, w, h);
    let r = DKD_RADIUS;
    for y in 0..h {
        for x in 0..w {
            if y < r || x < r || y + r >= h || x + r >= w {
                nms[y * w + x] = 0.0;
            }
        }
    }
    let by_score = |candidates: &mut Vec<usize>, values: &[f32]| {
        candidates.sort_by(|&a, &b| values[b].partial_cmp(&values[a]).expect("finite scores").then(a.cmp(&b)));
    };
    let picked: Vec<usize> = match threshold {
        None => {
            let mut all: Vec<usize> = (0..w * h).collect();
            by_score(&mut all, &nms);
            all.truncate(max_keypoints);
            all
        }
        Some(t) => {
            let above = |bound: f64| (0..w * h).filter(|&i| nms[i] as f64 > bound).collect::<Vec<_>>();
            let mut kept = if t > 0.0 { above(t as f64) } else { Vec::new() };
            if kept.is_empty() {
                let mean = score.iter().map(|&s| s as f64).sum::<f64>() / score.len() as f64;
                kept = above(mean);
            }
            if kept.len() > max_keypoints {
                by_score(&mut kept, score);
                kept.truncate(max_keypoints);
            }
            kept
        }
    };
    let last = [(w - 1) as f32, (h - 1) as f32];
    Ok(picked
        .into_iter()
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let residual = soft_argmax(score, (w, h), (x, y));
            // Where ALIKED samples the score: its normalised keypoint, in f32, back in pixels.
            let at: [f32; 2] = [0, 1].map(|a| {
                let unit = to_unit([x, y][a] as f32 + residual[a] as f32, last[a]);
                (unit + 1.0) / 2.0 * last[a]
            });
            ScoredKeypoint {
                position: [(x as f64 + residual[0]) as f32, (y as f64 + residual[1]) as f32],
                score: bilinear(score, (w, h), at) as f32,
            }
        })
        .collect())
}

/// ALIKED's `simple_nms`: the maxima of their 5×5 window, then twice more the maxima of what
/// their windows leave unsuppressed; everything else set to 0.
fn suppress(score: &[f32], w: usize, h: usize) -> Vec<f32> {
    let is_max = |values: &[f32]| -> Vec<bool> {
        let pooled = max_pool(values, w, h);
        values.iter().zip(&pooled).map(|(v, m)| v == m).collect()
    };
    let mut max_mask = is_max(score);
    for _ in 0..2 {
        let as_float: Vec<f32> = max_mask.iter().map(|&m| if m { 1.0 } else { 0.0 }).collect();
        let suppressed: Vec<bool> = max_pool(&as_float, w, h).into_iter().map(|v| v > 0.0).collect();
        let left: Vec<f32> = score.iter().zip(&suppressed).map(|(&s, &sup)| if sup { 0.0 } else { s }).collect();
        let new_max = is_max(&left);
        for i in 0..w * h {
            max_mask[i] |= new_max[i] && !suppressed[i];
        }
    }
    score.iter().zip(&max_mask).map(|(&s, &m)| if m { s } else { 0.0 }).collect()
}

/// The maximum over each pixel's (2r+1)² window, positions outside the map ignored.
fn max_pool(values: &[f32], w: usize, h: usize) -> Vec<f32> {
    let r = DKD_RADIUS;
    let window = |i: usize, n: usize| i.saturating_sub(r)..(i + r + 1).min(n);
    let mut rows = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = window(x, w).map(|xx| values[y * w + xx]).fold(f32::NEG_INFINITY, f32::max);
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = window(y, h).map(|yy| rows[yy * w + x]).fold(f32::NEG_INFINITY, f32::max);
        }
    }
    out
}

/// The softmax-weighted mean (dx, dy) over the (2r+1)² raw scores around (x, y), outside the
/// map counting as score 0.
fn soft_argmax(score: &[f32], (w, h): (usize, usize), (x, y): (usize, usize)) -> [f64; 2] {
    let r = DKD_RADIUS as i64;
    let at = |dx: i64, dy: i64| {
        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
        let inside = (0..w as i64).contains(&xx) && (0..h as i64).contains(&yy);
        if inside {
            score[yy as usize * w + xx as usize] as f64
        } else {
            0.0
        }
    };
    let offsets: Vec<(i64, i64)> = (-r..=r).flat_map(|dy| (-r..=r).map(move |dx| (dx, dy))).collect();
    let peak = offsets.iter().map(|&(dx, dy)| at(dx, dy)).fold(f64::NEG_INFINITY, f64::max);
    let (mut total, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for &(dx, dy) in &offsets {
        let e = ((at(dx, dy) - peak) / DKD_TEMPERATURE).exp();
        (total, sx, sy) = (total + e, sx + e * dx as f64, sy + e * dy as f64);
    }
    [sx / total, sy / total]
}

/// The map at (x, y), bilinearly, each corner outside the map counting as 0.
fn bilinear(score: &[f32], (w, h): (usize, usize), [x, y]: [f32; 2]) -> f64 {
    let (x, y) = (x as f64, y as f64);
    let (x0, y0) = (x.floor(), y.floor());
    let mut sum = 0.0;
    for (cy, wy) in [(y0, 1.0 - (y - y0)), (y0 + 1.0, y - y0)] {
        for (cx, wx) in [(x0, 1.0 - (x - x0)), (x0 + 1.0, x - x0)] {
            if cx >= 0.0 && cy >= 0.0 && cx < w as f64 && cy < h as f64 {
                sum += score[cy as usize * w + cx as usize] as f64 * wy * wx;
            }
        }
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference's own check: an isolated peak with four equal neighbours is kept alone
    /// and not moved; lowering one neighbour moves it towards the opposite one.
    #[test]
    fn an_isolated_peak_is_kept_and_refined_towards_its_stronger_side() {
        let (w, h) = (9, 9);
        let mut s = vec![0f32; w * h];
        let at = |x: usize, y: usize| y * w + x;
        s[at(4, 4)] = 0.9;
        for (x, y) in [(5, 4), (4, 3), (4, 5), (3, 4)] {
            s[at(x, y)] = 0.5;
        }
        let nms = suppress(&s, w, h);
        assert_eq!(nms.iter().filter(|&&v| v > 0.0).count(), 1);
        assert_eq!(nms[at(4, 4)], 0.9);
        let kp = dkd_keypoints(&s, (w, h), 1, None).unwrap();
        assert_eq!(kp[0].position, [4.0, 4.0]);
        assert!((kp[0].score - 0.9).abs() < 1e-6);
        s[at(3, 4)] = 0.3;
        let kp = dkd_keypoints(&s, (w, h), 1, None).unwrap();
        assert!(kp[0].position[0] > 4.0 && kp[0].position[1] == 4.0, "{:?}", kp[0]);
    }

    /// A maximum inside the window of a stronger one is suppressed, and a position shadowed
    /// only by that suppressed one is kept in the second round.
    #[test]
    fn suppression_rounds_keep_maxima_outside_the_stronger_windows() {
        let (w, h) = (12, 5);
        let mut s = vec![0f32; w * h];
        // Row 2: a peak at x = 2; x = 4 lies in its window; x = 6 lies in x = 4's only.
        s[2 * w + 2] = 0.9;
        s[2 * w + 4] = 0.8;
        s[2 * w + 6] = 0.7;
        let nms = suppress(&s, w, h);
        let kept: Vec<usize> = (0..w * h).filter(|&i| nms[i] > 0.0).collect();
        assert_eq!(kept, vec![2 * w + 2, 2 * w + 6]);
    }

    #[test]
    fn the_border_is_ignored_and_threshold_mode_keeps_raster_order() {
        let (w, h) = (10, 10);
        let mut s = vec![0.1f32; w * h];
        s[w + 5] = 0.99; // row 1: inside the ignored border
        s[5 * w + 7] = 0.6;
        s[3 * w + 2] = 0.5;
        let kp = dkd_keypoints(&s, (w, h), 10, Some(0.2)).unwrap();
        let positions: Vec<[f32; 2]> = kp.iter().map(|k| k.position.map(f32::round)).collect();
        assert_eq!(positions, vec![[2.0, 3.0], [7.0, 5.0]]);
        let best = dkd_keypoints(&s, (w, h), 1, Some(0.2)).unwrap();
        assert_eq!(best[0].position.map(f32::round), [7.0, 5.0]);
        assert!(dkd_keypoints(&s, (w, h), 0, None).is_err());
        assert!(dkd_keypoints(&s, (w, 9), 3, None).is_err());
    }

    /// The round trip is the identity up to f32 rounding, and can land just below an integer.
    #[test]
    fn the_coordinate_round_trip_rounds_as_f32() {
        let last = 332.0;
        let below = (0..333).filter(|&x| round_trip(x as f32, last).trunc() < x as f32).count();
        assert!(below > 0, "some integer x land below themselves");
        for x in [0.0f32, 1.0, 17.25, 331.9] {
            assert!((round_trip(x, last) - x).abs() < 1e-4);
            assert!((grid_position(x, last) - x).abs() < 1e-4);
        }
    }
}
