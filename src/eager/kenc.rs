//! Keypoint normalisation and the keypoint encoder (design §2, §3).

use candle_core::{Module, Tensor};

use super::layers::{Mlp, Params};
use crate::error::Result;
use crate::layout::Layout;

/// keypoints [M, 2] in pixels, image (W, H) → pn = (p − size/2) / (0.7·max(W, H)).
pub fn normalize_keypoints(keypoints: &Tensor, (w, h): (f32, f32)) -> Result<Tensor> {
    let center = Tensor::new(&[[w * 0.5, h * 0.5]], keypoints.device())?;
    let scale = 0.7 * w.max(h);
    Ok((keypoints.broadcast_sub(&center)? / scale as f64)?)
}

pub struct KeypointEncoder {
    mlp: Mlp,
}

impl KeypointEncoder {
    pub fn load(params: &dyn Params, layout: &Layout) -> Result<Self> {
        Ok(Self { mlp: Mlp::load(params, &layout.kenc)? })
    }

    /// pn [M, 2] → kenc(pn) [M, D].
    pub fn forward(&self, normalized: &Tensor) -> Result<Tensor> {
        Ok(self.mlp.forward(normalized)?)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    /// 640×480: centre (320, 240), scale 0.7·640 = 448.
    #[test]
    fn keypoints_normalise_about_the_centre_by_the_longest_side() {
        let kp = Tensor::new(&[[768f32, 240.0], [0.0, 0.0]], &Device::Cpu).unwrap();
        let pn: Vec<f32> = normalize_keypoints(&kp, (640.0, 480.0)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let expected = [1.0, 0.0, -320.0 / 448.0, -240.0 / 448.0];
        assert!(pn.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-6), "{pn:?}");
    }
}
