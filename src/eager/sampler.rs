//! Bilinear descriptor sampling at the keypoints (design §2).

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
    let (indices, weights) = bilinear_taps(keypoints, (w, h), stride);
    let indices = Tensor::from_vec(indices, 4 * m, device)?;
    let weights = Tensor::from_vec(weights, (4, m, 1), device)?;
    let corners = rows.index_select(&indices, 0)?.reshape((4, m, d))?;
    let sampled = corners.broadcast_mul(&weights)?.sum(0)?;
    Ok(l2_normalize(&sampled, 1)?)
}

/// The four bilinear taps of every keypoint on a w×h map: flat map indices and weights,
/// corner-major ((x0, y0), (x0, y1), (x1, y0), (x1, y1)), weight 0 where a corner is outside.
pub fn bilinear_taps(keypoints: &[[f32; 2]], size: (usize, usize), stride: usize) -> (Vec<u32>, Vec<f32>) {
    let s = stride as f32;
    let positions: Vec<[f32; 2]> = keypoints.iter().map(|&[x, y]| [(x + 0.5) / s - 0.5, (y + 0.5) / s - 0.5]).collect();
    bilinear_at(&positions, size)
}

/// The four bilinear taps of map positions (u, v) on a w×h map, as `bilinear_taps` orders
/// and weighs them.
pub fn bilinear_at(positions: &[[f32; 2]], (w, h): (usize, usize)) -> (Vec<u32>, Vec<f32>) {
    let mut indices = Vec::with_capacity(4 * positions.len());
    let mut weights = Vec::with_capacity(4 * positions.len());
    for corner in 0..4 {
        for &[u, v] in positions {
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
    (indices, weights)
}

/// Keypoints as a [M, 2] tensor.
pub fn keypoint_tensor(keypoints: &[[f32; 2]], device: &Device) -> Result<Tensor> {
    let flat: Vec<f32> = keypoints.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (keypoints.len(), 2), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stride 8: pixel (7.5, 3.5) sits at map position (0.5, 0), halfway between map pixels
    /// (0, 0) and (1, 0); at stride 1 a pixel is its own map position.
    #[test]
    fn bilinear_taps_follow_the_pixel_centre_convention() {
        let (indices, weights) = bilinear_taps(&[[7.5, 3.5]], (3, 2), 8);
        // Corners (x0, y0), (x0, y1), (x1, y0), (x1, y1) = (0, 0), (0, 1), (1, 0), (1, 1).
        assert_eq!(indices, vec![0, 3, 1, 4]);
        assert_eq!(weights, vec![0.5, 0.0, 0.5, 0.0]);
        let (indices, weights) = bilinear_taps(&[[2.0, 1.0]], (3, 2), 1);
        assert_eq!((indices[0], weights[0]), (5, 1.0));
        assert!(weights[1..].iter().all(|&w| w == 0.0));
    }

    #[test]
    fn sampled_descriptors_are_the_interpolated_normalised_map() {
        let dense = [0f32, 4.0, 9.0, 9.0, 9.0, 9.0, 3.0, 3.0, 9.0, 9.0, 9.0, 9.0];
        let dense = Tensor::from_slice(&dense, (1, 2, 2, 3), &Device::Cpu).unwrap();
        let d: Vec<f32> =
            sample_descriptors(&dense, &[[7.5, 3.5]], 8).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let norm = 13f32.sqrt();
        assert!((d[0] - 2.0 / norm).abs() < 1e-6 && (d[1] - 3.0 / norm).abs() < 1e-6, "{d:?}");
    }
}
