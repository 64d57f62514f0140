//! Bilinear descriptor sampling at the keypoints (design §2). Built from Gather, since
//! GridSample is slow in tract (RUNTIME-NOTES); index arithmetic is done in float.

use super::backbone::l2_normalize;
use super::builder::{Elem, GraphBuilder, Value};

/// dense [1, D, h, w], keypoints [M, 2] in image pixels → descriptors [M, D], L2-normalised.
/// Map position u = (x + 0.5)/s − 0.5; corners outside the map contribute zero.
pub fn sample_descriptors(g: &mut GraphBuilder, dense: &Value, keypoints: &Value) -> Value {
    let d = g.weights().config.descriptor_dim as i64;
    let stride = g.layout().backbone.stride() as f32;
    g.scoped("sampler", |g| {
        let dims = g.shape_f32(dense);
        let h_idx = g.const_i64(&[2]);
        let w_idx = g.const_i64(&[3]);
        let map_h = g.gather(&dims, &h_idx, 0);
        let map_w = g.gather(&dims, &w_idx, 0);
        let one = g.scalar(1.0);
        let max_x = g.sub(&map_w, &one);
        let max_y = g.sub(&map_h, &one);

        let half = g.scalar(0.5);
        let inv_stride = g.scalar(1.0 / stride);
        let shifted = g.add(keypoints, &half);
        let scaled = g.mul(&shifted, &inv_stride);
        let pos = g.sub(&scaled, &half);
        let x = g.slice(&pos, &[0], &[1], &[1]);
        let y = g.slice(&pos, &[1], &[2], &[1]);
        let flat = g.reshape(dense, &[d, -1]);
        let rows = g.transpose(&flat, &[1, 0]);
        let sampled = interpolate(g, &rows, &map_w, [&x, &y], [&max_x, &max_y]);
        l2_normalize(g, &sampled, -1)
    })
}

/// A map given as rows [h·w, C] (row-major, `width` w) bilinearly interpolated at positions
/// (x, y) [M, 1] in map pixels, the map's last pixel at `last` (x, y): [M, C], corners
/// outside the map contributing zero.
fn interpolate(g: &mut GraphBuilder, rows: &Value, width: &Value, at: [&Value; 2], last: [&Value; 2]) -> Value {
    let mut sum: Option<Value> = None;
    for tap in taps(g, at[0], at[1], last[0], last[1]) {
        let corner = tap.gather(g, rows, width);
        let term = g.mul(&corner, &tap.weight);
        sum = Some(match sum {
            None => term,
            Some(acc) => g.add(&acc, &term),
        });
    }
    sum.expect("four corners")
}

/// One of the four bilinear taps of positions [M, 1]: its coordinates clamped into the map
/// and its weight [M, 1], zero where the tap lies outside the map.
pub struct Tap {
    pub x: Value,
    pub y: Value,
    pub weight: Value,
}

impl Tap {
    /// The rows [M, C] at this tap of a map given as rows [h·w, C] (row-major, `width` w).
    pub fn gather(&self, g: &mut GraphBuilder, rows: &Value, width: &Value) -> Value {
        let index = self.index(g, width);
        g.gather(rows, &index, 0)
    }

    /// The flat pixel index (i64 [M]) of this tap in a row-major map of `width` w.
    pub fn index(&self, g: &mut GraphBuilder, width: &Value) -> Value {
        flat_index(g, &self.x, &self.y, width)
    }
}

/// The flat index (i64, flattened) of pixels (x, y) in a row-major map of `width` w.
pub fn flat_index(g: &mut GraphBuilder, x: &Value, y: &Value, width: &Value) -> Value {
    let row = g.mul(y, width);
    let flat_index = g.add(&row, x);
    let flat_index = g.cast(&flat_index, Elem::I64);
    g.reshape(&flat_index, &[-1])
}

/// The four bilinear taps of map positions (x, y) [M, 1] on a map whose last pixel is
/// (max_x, max_y), all as f32.
pub fn taps(g: &mut GraphBuilder, x: &Value, y: &Value, max_x: &Value, max_y: &Value) -> Vec<Tap> {
    let one = g.scalar(1.0);
    let x0 = g.unary("Floor", x);
    let y0 = g.unary("Floor", y);
    let x1 = g.add(&x0, &one);
    let y1 = g.add(&y0, &one);
    let fx1 = g.sub(x, &x0);
    let fy1 = g.sub(y, &y0);
    let fx0 = g.sub(&one, &fx1);
    let fy0 = g.sub(&one, &fy1);
    // Each corner coordinate clamped once, its 0/1 "inside" folded into its weight.
    let mut clamped = |c: &Value, w: &Value, max: &Value| {
        let (c, inside) = clamp_to_map(g, c, max);
        (c, g.mul(w, &inside))
    };
    let columns = [clamped(&x0, &fx0, max_x), clamped(&x1, &fx1, max_x)];
    let rows = [clamped(&y0, &fy0, max_y), clamped(&y1, &fy1, max_y)];
    let mut taps = Vec::new();
    for (x, wx) in &columns {
        for (y, wy) in &rows {
            taps.push(Tap { x: x.clone(), y: y.clone(), weight: g.mul(wx, wy) });
        }
    }
    taps
}

/// Clamps a corner coordinate into [0, max] and says (as 0/1) whether it was inside.
fn clamp_to_map(g: &mut GraphBuilder, c: &Value, max: &Value) -> (Value, Value) {
    let zero = g.scalar(0.0);
    let low = g.op("Max", &[c, &zero], vec![]);
    let clamped = g.op("Min", &[&low, max], vec![]);
    let inside = g.op("Equal", &[c, &clamped], vec![]);
    let inside = g.cast(&inside, Elem::F32);
    (clamped, inside)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::graph::builder::testing::{close, run};
    use crate::weights::Weights;

    /// Stride 8: pixel (7.5, 3.5) sits at map position u = (7.5 + 0.5)/8 − 0.5 = 0.5,
    /// v = (3.5 + 0.5)/8 − 0.5 = 0, halfway between map pixels (0, 0) and (1, 0).
    #[test]
    fn bilinear_tap_at_a_known_sub_pixel_position() {
        let weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
        // D = 64 channels on a 2×3 map: channel 0 row 0 = [0, 4, 9], channel 1 row 0 =
        // [3, 3, 9], every other channel 0.
        let d = weights.config.descriptor_dim;
        let mut dense = vec![0f32; d * 6];
        dense[..12].copy_from_slice(&[0.0, 4.0, 9.0, 9.0, 9.0, 9.0, 3.0, 3.0, 9.0, 9.0, 9.0, 9.0]);
        let out = run(&weights, &[("dense", &[1, d, 2, 3], &dense), ("kp", &[1, 2], &[7.5, 3.5])], |g, x| {
            vec![(sample_descriptors(g, &x[0], &x[1]), 2)]
        });
        // (0.5·0 + 0.5·4, 0.5·3 + 0.5·3) = (2, 3), L2-normalised.
        let norm = 13f32.sqrt();
        let mut expected = vec![0f32; d];
        (expected[0], expected[1]) = (2.0 / norm, 3.0 / norm);
        assert!(close(&out[0].1, &expected, 1e-6), "{:?}", out[0].1);
    }
}
