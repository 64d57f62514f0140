//! Bilinear descriptor sampling at the keypoints (SPEC §2). Built from Gather, since
//! GridSample is slow in tract (RUNTIME-NOTES); index arithmetic is done in float.

use super::backbone::l2_normalize;
use super::builder::{Elem, GraphBuilder, Value};

/// dense [1, D, h, w], keypoints [M, 2] in image pixels → descriptors [M, D], L2-normalised.
/// Map position u = (x + 0.5)/s − 0.5; corners outside the map contribute zero.
pub fn sample_descriptors(g: &mut GraphBuilder, dense: &Value, keypoints: &Value) -> Value {
    let config = g.weights().config.clone();
    let d = config.descriptor_dim as i64;
    let stride = config.backbone.stride() as f32;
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
        let x0 = g.unary("Floor", &x);
        let y0 = g.unary("Floor", &y);
        let x1 = g.add(&x0, &one);
        let y1 = g.add(&y0, &one);
        let fx1 = g.sub(&x, &x0);
        let fy1 = g.sub(&y, &y0);
        let fx0 = g.sub(&one, &fx1);
        let fy0 = g.sub(&one, &fy1);

        let flat = g.reshape(dense, &[d, -1]);
        let rows = g.transpose(&flat, &[1, 0]);
        let mut sum: Option<Value> = None;
        for (cx, wx) in [(&x0, &fx0), (&x1, &fx1)] {
            for (cy, wy) in [(&y0, &fy0), (&y1, &fy1)] {
                let (xc, x_in) = clamp_to_map(g, cx, &max_x);
                let (yc, y_in) = clamp_to_map(g, cy, &max_y);
                let inside = g.mul(&x_in, &y_in);
                let weight = g.mul(wx, wy);
                let weight = g.mul(&weight, &inside);
                let row = g.mul(&yc, &map_w);
                let flat_index = g.add(&row, &xc);
                let flat_index = g.cast(&flat_index, Elem::I64);
                let flat_index = g.reshape(&flat_index, &[-1]);
                let corner = g.gather(&rows, &flat_index, 0);
                let term = g.mul(&corner, &weight);
                sum = Some(match sum {
                    None => term,
                    Some(acc) => g.add(&acc, &term),
                });
            }
        }
        l2_normalize(g, &sum.expect("four corners"), -1)
    })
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
