//! The whole model, eagerly, in the order of design §3: the oracle the exported graphs are
//! held to, and the model that training differentiates.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};

use super::arms::Arms;
use super::aux::{AuxHeads, AuxOutputs};
use super::backbone::{Backbone, BackboneOutputs};
use super::gnn::Gnn;
use super::kenc::{normalize_keypoints, KeypointEncoder};
use super::layers::Params;
use super::matcher::{intersect, mutual_matches};
use super::sampler::keypoint_tensor;
use super::sinkhorn::{log_sinkhorn, Sinkhorn};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::image::Image;
use crate::layout::{ArmFeatures, Layout};
use crate::matches::Matches;
use crate::weights::Weights;

/// Parameters straight from `Weights`, as constant tensors.
pub struct WeightParams<'a> {
    pub weights: &'a Weights,
    pub device: Device,
}

impl Params for WeightParams<'_> {
    fn tensor(&self, name: &str) -> Result<Tensor> {
        let p = self.weights.get(name);
        Ok(Tensor::from_slice(&p.data, p.shape.as_slice(), &self.device)?)
    }
}

/// Auxiliary head probabilities by graph output name (`overlap0`, `depth_a1`, …).
pub type AuxByName = BTreeMap<&'static str, Vec<f32>>;

/// One side of a pair: its keypoints (pixels) and the image size (W, H) they live in.
pub struct Side<'a> {
    pub keypoints: &'a [[f32; 2]],
    pub image_size: (f32, f32),
}

/// Everything the model computes for a pair.
pub struct Forward {
    /// Score matrices [arms, M, N] before the dustbins.
    pub scores: Tensor,
    /// Log assignment [arms, M+1, N+1].
    pub log_assignment: Tensor,
    pub arms: ArmFeatures<Tensor>,
    /// The auxiliary heads' logits (before the sigmoid).
    pub aux: AuxOutputs,
}

pub struct Man {
    pub config: ModelConfig,
    pub layout: Layout,
    backbone: Backbone,
    kenc: KeypointEncoder,
    gnn: Gnn,
    arms: Arms,
    sinkhorn: Sinkhorn,
    aux: AuxHeads,
}

impl Man {
    pub fn load(params: &dyn Params, config: &ModelConfig) -> Result<Self> {
        let layout = Layout::new(config);
        Ok(Self {
            config: config.clone(),
            backbone: Backbone::load(params, &layout.backbone)?,
            kenc: KeypointEncoder::load(params, &layout)?,
            gnn: Gnn::load(params, &layout, config.heads)?,
            arms: Arms::load(params, &layout, config.descriptor_dim)?,
            sinkhorn: Sinkhorn::load(params, &layout)?,
            aux: AuxHeads::load(params, &layout)?,
            layout,
        })
    }

    pub fn from_weights(weights: &Weights) -> Result<Self> {
        let params = WeightParams { weights, device: Device::Cpu };
        Self::load(&params, &weights.config)
    }

    /// image [1, C, H, W] → dense [1, D, H/s, W/s] (and the score map of `alike`).
    pub fn backbone(&self, image: &Tensor) -> Result<BackboneOutputs> {
        self.backbone.forward(image)
    }

    /// Descriptors of the keypoints in an image: backbone, then sampling (for `aliked`, its
    /// SDDH head).
    pub fn describe(&self, image: &Tensor, keypoints: &[[f32; 2]]) -> Result<Tensor> {
        self.backbone.describe(image, keypoints, self.layout.backbone.stride())
    }

    /// descriptors [M, D], [N, D] → everything after them (the matcher graph's work).
    pub fn forward_matcher(&self, sides: [Side; 2], descriptors: [&Tensor; 2], iterations: usize) -> Result<Forward> {
        if sides.iter().any(|s| s.keypoints.is_empty()) {
            return Err(Error::keypoints("keypoints", "the eager forward needs at least one per image"));
        }
        let device = descriptors[0].device();
        let mut x = Vec::new();
        for (side, desc) in sides.iter().zip(descriptors) {
            let kp = keypoint_tensor(side.keypoints, device)?;
            let pn = normalize_keypoints(&kp, side.image_size)?;
            x.push((desc + self.kenc.forward(&pn)?)?);
        }
        let (f0, f1) = self.gnn.forward(&x[0], &x[1])?;
        let arms = self.arms.forward(&f0, &f1)?;
        let scores = self.arms.score_matrices(&arms)?;
        let transport = self.sinkhorn.add_dustbins(&scores)?;
        let log_assignment = log_sinkhorn(&transport, iterations)?;
        let aux = self.aux.forward(&arms)?;
        Ok(Forward { scores, log_assignment, arms, aux })
    }

    /// Matches from a log assignment [arms, M+1, N+1]: per arm, then intersected.
    pub fn matches(&self, log_assignment: &Tensor) -> Result<Matches> {
        let (a, m1, n1) = log_assignment.dims3()?;
        let flat: Vec<f32> = log_assignment.flatten_all()?.to_vec1()?;
        let per_arm: Vec<Matches> = flat
            .chunks_exact(m1 * n1)
            .map(|p| mutual_matches(p, m1 - 1, n1 - 1, self.config.match_threshold))
            .collect();
        debug_assert_eq!(per_arm.len(), a);
        Ok(if per_arm.len() == 1 { per_arm.into_iter().next().expect("one arm") } else { intersect(&per_arm) })
    }

    /// Both images and keypoint sets → matches, the forward pass and aux probabilities by
    /// graph output name.
    pub fn match_images(
        &self,
        images: [&Image; 2],
        keypoints: [&[[f32; 2]]; 2],
        iterations: usize,
    ) -> Result<(Matches, Forward, AuxByName)> {
        let channels = self.layout.backbone.input_channels();
        let describe = |i: usize| self.describe(&image_tensor(images[i], channels)?, keypoints[i]);
        let (desc0, desc1) = (describe(0)?, describe(1)?);
        let sides = [0, 1].map(|i| Side { keypoints: keypoints[i], image_size: images[i].size() });
        let forward = self.forward_matcher(sides, [&desc0, &desc1], iterations)?;
        let matches = self.matches(&forward.log_assignment)?;
        let aux = self.aux.probabilities(&forward.aux)?.into_iter().collect();
        Ok((matches, forward, aux))
    }
}

/// An image as a [1, C, H, W] tensor in the backbone's channels.
pub fn image_tensor(image: &Image, channels: usize) -> Result<Tensor> {
    let planes = image.planes(channels);
    Ok(Tensor::from_slice(&planes, (1, channels, image.height, image.width), &Device::Cpu)?)
}
