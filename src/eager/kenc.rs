//! Keypoint normalisation and the keypoint encoder (SPEC §2, §3).

use candle_core::{Module, Tensor};

use super::layers::{Mlp, Params};
use crate::config::ModelConfig;
use crate::error::Result;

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
    pub fn load(params: &dyn Params, config: &ModelConfig) -> Result<Self> {
        Ok(Self { mlp: Mlp::load(params, "kenc", config.kenc_dims().len() - 1)? })
    }

    /// pn [M, 2] → kenc(pn) [M, D].
    pub fn forward(&self, normalized: &Tensor) -> Result<Tensor> {
        Ok(self.mlp.forward(normalized)?)
    }
}
