//! Keypoint normalisation and the keypoint encoder (design §2, §3).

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
    let kenc = &g.layout().kenc;
    g.scoped("kenc", |g| g.mlp(normalized, kenc))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::graph::builder::testing::{close, run};
    use crate::weights::Weights;

    /// 640×480: centre (320, 240), scale 0.7·640 = 448.
    #[test]
    fn keypoints_normalise_about_the_centre_by_the_longest_side() {
        let weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
        let kp = [768.0, 240.0, 0.0, 0.0];
        let out = run(&weights, &[("kp", &[2, 2], &kp), ("size", &[1, 2], &[640.0, 480.0])], |g, x| {
            vec![(normalize_keypoints(g, &x[0], &x[1]), 2)]
        });
        assert!(close(&out[0].1, &[1.0, 0.0, -320.0 / 448.0, -240.0 / 448.0], 1e-6), "{:?}", out[0].1);
    }
}
