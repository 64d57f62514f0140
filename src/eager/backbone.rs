//! γ, the dense description network (SPEC §3): SuperPoint-style VGG, stride 8.

use candle_core::{Module, Tensor};

use super::layers::{l2_normalize, Conv2d, Params};
use crate::config::{BackboneKind, ModelConfig};
use crate::error::Result;
use crate::weights::backbone_convs;

pub struct Backbone {
    convs: Vec<(&'static str, Conv2d)>,
}

impl Backbone {
    pub fn load(params: &dyn Params, config: &ModelConfig) -> Result<Self> {
        match config.backbone.kind {
            BackboneKind::Vgg => {}
        }
        let convs = backbone_convs(config)
            .into_iter()
            .map(|(name, _, _, k)| Ok((name, Conv2d::load(params, &format!("backbone.{name}"), k)?)))
            .collect::<Result<_>>()?;
        Ok(Self { convs })
    }

    /// image [1, 1, H, W] → dense [1, D, H/8, W/8], L2-normalised per pixel.
    pub fn forward(&self, image: &Tensor) -> Result<Tensor> {
        let mut x = image.clone();
        for (name, conv) in &self.convs {
            x = conv.forward(&x)?;
            if *name != "convDb" {
                x = x.relu()?;
            }
            if matches!(*name, "conv1b" | "conv2b" | "conv3b") {
                x = max_pool_2x2(&x)?;
            }
        }
        Ok(l2_normalize(&x, 1)?)
    }
}

/// 2×2 max-pool, stride 2, floor rounding. Written as reshape + max because candle's
/// `max_pool2d` backward is scaled wrong (RUNTIME-NOTES) and training uses this path.
pub fn max_pool_2x2(x: &Tensor) -> candle_core::Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let (h2, w2) = (h / 2, w / 2);
    x.narrow(2, 0, 2 * h2)?.narrow(3, 0, 2 * w2)?.reshape((n, c, h2, 2, w2, 2))?.max(5)?.max(3)
}
