//! Keypoint normalisation and the keypoint encoder (SPEC §2, §3).

use super::builder::{GraphBuilder, Value};

/// keypoints [M, 2] in pixels, image_size [1, 2] as (W, H) → pn = (p − size/2) / (0.7·max(W, H)).
pub fn normalize_keypoints(g: &mut GraphBuilder, keypoints: &Value, image_size: &Value) -> Value {
    g.scoped("normalize", |g| {
        let half = g.scalar(0.5);
        let center = g.mul(image_size, &half);
        let longest = g.reduce("ReduceMax", image_size, &[1], true);
        let factor = g.scalar(0.7);
        let scale = g.mul(&longest, &factor);
        let centered = g.sub(keypoints, &center);
        g.div(&centered, &scale)
    })
}

/// pn [M, 2] → kenc(pn) [M, D], to be added to the descriptors.
pub fn keypoint_encoder(g: &mut GraphBuilder, normalized: &Value) -> Value {
    let layers = g.weights().config.kenc_dims().len() - 1;
    g.scoped("kenc", |g| g.mlp(normalized, "kenc", layers))
}
