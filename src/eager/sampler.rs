//! Bilinear descriptor sampling at the keypoints (SPEC §2).

use candle_core::{Device, Tensor};

use super::layers::l2_normalize;
use crate::error::Result;

/// dense [1, D, h, w], keypoints in image pixels → descriptors [M, D], L2-normalised.
/// Map position u = (x + 0.5)/s − 0.5; corners outside the map contribute zero. Indices and
/// weights come from the (constant) coordinates, so gradients flow into the dense map only.
pub fn sample_descriptors(dense: &Tensor, keypoints: &[[f32; 2]], stride: usize) -> Result<Tensor> {
    let (_, d, h, w) = dense.dims4()?;
    let m = keypoints.len();
    let device = dense.device();
    let rows = dense.reshape((d, h * w))?.t()?.contiguous()?; // [h·w, D]
    let mut indices = Vec::with_capacity(4 * m);
    let mut weights = Vec::with_capacity(4 * m);
    for corner in 0..4 {
        for &[x, y] in keypoints {
            let (u, v) = ((x + 0.5) / stride as f32 - 0.5, (y + 0.5) / stride as f32 - 0.5);
            let (x0, y0) = (u.floor(), v.floor());
            let (cx, cy) = (x0 + (corner / 2) as f32, y0 + (corner % 2) as f32);
            let wx = if corner / 2 == 0 { 1.0 - (u - x0) } else { u - x0 };
            let wy = if corner % 2 == 0 { 1.0 - (v - y0) } else { v - y0 };
            let inside = cx >= 0.0 && cy >= 0.0 && cx <= (w - 1) as f32 && cy <= (h - 1) as f32;
            let (ix, iy) = (cx.clamp(0.0, (w - 1) as f32), cy.clamp(0.0, (h - 1) as f32));
            indices.push((iy as usize * w + ix as usize) as u32);
            weights.push(if inside { wx * wy } else { 0.0 });
        }
    }
    let indices = Tensor::from_vec(indices, 4 * m, device)?;
    let weights = Tensor::from_vec(weights, (4, m, 1), device)?;
    let corners = rows.index_select(&indices, 0)?.reshape((4, m, d))?;
    let sampled = corners.broadcast_mul(&weights)?.sum(0)?;
    Ok(l2_normalize(&sampled, 1)?)
}

/// Keypoints as a [M, 2] tensor.
pub fn keypoint_tensor(keypoints: &[[f32; 2]], device: &Device) -> Result<Tensor> {
    let flat: Vec<f32> = keypoints.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (keypoints.len(), 2), device)?)
}
