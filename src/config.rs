//! Model configuration: every architectural choice of design §3 as a field, with presets and
//! validation. The config travels with the weights (safetensors metadata) and the graphs
//! (ONNX `metadata_props`), so a file always explains itself.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Kind of dense description network γ.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    /// SuperPoint-style VGG: conv1a/b … conv4a/b, max-pool after stages 1–3, convDa, convDb.
    Vgg,
    /// ALIKE's ALNet (design §3a): stride 1, RGB input, a keypoint score map beside the dense map.
    Alike,
    /// ALIKED (design §3b): ALNet's successor with deformable convolutions in block3 and
    /// block4, a score head of its own and the SDDH descriptor head at the keypoints.
    Aliked,
}

impl std::fmt::Display for BackboneKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            BackboneKind::Vgg => "vgg",
            BackboneKind::Alike => "alike",
            BackboneKind::Aliked => "aliked",
        })
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    pub kind: BackboneKind,
    /// Channel widths of the four stages (vgg: conv1 … conv4; alike: c1 … c4 of block1 … block4).
    pub widths: [usize; 4],
    /// Width of the descriptor head's hidden layer: vgg's convDa; alike's convhead1, 0 for the
    /// variants without it (t, s, n); 0 for aliked, whose heads have fixed widths.
    pub head_width: usize,
    /// aliked's SDDH descriptor head (absent for the other kinds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sddh: Option<SddhConfig>,
}

/// ALIKED's SDDH descriptor head: the K×K patch of the dense map around a keypoint predicts
/// the offsets of M samples, whose features are aggregated into the descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SddhConfig {
    /// K, the side of the patch.
    pub kernel: usize,
    /// M, the samples per keypoint.
    pub samples: usize,
}

/// Type of one GNN layer: attention over the own keypoints or the other image's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LayerKind {
    #[serde(rename = "self")]
    SelfAttention,
    #[serde(rename = "cross")]
    CrossAttention,
}

/// Single arm (SuperGlue-like, the paper's models #1/#2) or the three arms match/alpha/beta.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmMode {
    Single,
    Multi,
}

/// Which auxiliary heads (training only, optional graph outputs) the model has.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuxConfig {
    /// φ: overlap probability on the match-arm features.
    pub overlap: bool,
    /// ψ_A, ψ_B: near/far depth region on the alpha and beta features (multi-arm only).
    pub depth: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub backbone: BackboneConfig,
    /// D, the descriptor and feature width.
    pub descriptor_dim: usize,
    /// h, the number of attention heads (contiguous channel blocks of D/h).
    pub heads: usize,
    /// GNN layer types in order.
    pub layers: Vec<LayerKind>,
    /// Hidden widths of the keypoint encoder; its input is 2 and its output D.
    pub kenc_widths: Vec<usize>,
    /// Hidden widths of each arm MLP; input and output are D.
    pub arm_widths: Vec<usize>,
    pub arms: ArmMode,
    /// Whether `arm.match` is an MLP (true) or the identity (false, single arm only: what a
    /// SuperGlue import produces).
    pub match_arm: bool,
    pub aux: AuxConfig,
    /// T, the default number of Sinkhorn iterations (an export may override it).
    pub sinkhorn_iterations: usize,
    /// A match is kept when exp(P[i, j]) exceeds this.
    pub match_threshold: f32,
}

/// Names of the presets `ModelConfig::preset` knows.
pub const PRESETS: &[&str] = &["superglue-size", "superglue-size-single", "tiny", "tiny-single"];

impl ModelConfig {
    pub fn preset(name: &str) -> Result<Self> {
        let config = match name {
            "superglue-size" => Self::superglue_size(),
            "superglue-size-single" => Self::superglue_size().single_arm(),
            "tiny" => Self::tiny(),
            "tiny-single" => Self::tiny().single_arm(),
            _ => {
                return Err(Error::config(
                    format!("preset `{name}`"),
                    format!("unknown (known: {})", PRESETS.join(", ")),
                ))
            }
        };
        config.validate()?;
        Ok(config)
    }

    /// The size of SuperGlue's outdoor model: D = 256, 4 heads, [self, cross] × 9.
    fn superglue_size() -> Self {
        Self {
            backbone: BackboneConfig {
                kind: BackboneKind::Vgg,
                widths: [64, 64, 128, 128],
                head_width: 256,
                sddh: None,
            },
            descriptor_dim: 256,
            heads: 4,
            layers: alternating_layers(9),
            kenc_widths: vec![32, 64, 128, 256],
            arm_widths: vec![256],
            arms: ArmMode::Multi,
            match_arm: true,
            aux: AuxConfig { overlap: true, depth: true },
            sinkhorn_iterations: 100,
            match_threshold: 0.2,
        }
    }

    /// Small enough to train on a 2-core machine (about 0.4M parameters).
    fn tiny() -> Self {
        Self {
            backbone: BackboneConfig { kind: BackboneKind::Vgg, widths: [16, 32, 64, 64], head_width: 128, sddh: None },
            descriptor_dim: 64,
            heads: 4,
            layers: alternating_layers(2),
            kenc_widths: vec![32, 64],
            arm_widths: vec![64],
            arms: ArmMode::Multi,
            match_arm: true,
            aux: AuxConfig { overlap: true, depth: true },
            sinkhorn_iterations: 20,
            match_threshold: 0.2,
        }
    }

    /// The single-arm twin: the match matrix only, no depth heads (they need alpha/beta).
    fn single_arm(mut self) -> Self {
        self.arms = ArmMode::Single;
        self.aux.depth = false;
        self
    }

    /// Reads a config JSON file; errors name the file.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_json(&text).map_err(|e| Error::config(path.display(), "invalid model config").caused_by(e))
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let config: Self =
            serde_json::from_str(text).map_err(|e| Error::config("model config", format!("invalid JSON: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a config always serialises")
    }

    pub fn validate(&self) -> Result<()> {
        let fail = |field: &str, msg: String| Err(Error::config(field, msg));
        let d = self.descriptor_dim;
        if d == 0 {
            return fail("descriptor_dim", "must be positive".into());
        }
        if self.heads == 0 || !d.is_multiple_of(self.heads) {
            return fail("heads", format!("{} must be positive and divide descriptor_dim = {d}", self.heads));
        }
        let b = &self.backbone;
        if b.widths.contains(&0) || (b.kind == BackboneKind::Vgg && b.head_width == 0) {
            return fail(
                "backbone",
                format!(
                    "widths must be positive (backbone.widths {:?}, backbone.head_width {})",
                    b.widths, b.head_width
                ),
            );
        }
        if matches!(b.kind, BackboneKind::Alike | BackboneKind::Aliked) && !d.is_multiple_of(4) {
            return fail(
                "descriptor_dim",
                format!(
                    "an {} backbone concatenates four D/4 maps: descriptor_dim = {d} must be a multiple of 4",
                    b.kind
                ),
            );
        }
        match (b.kind, b.sddh) {
            (BackboneKind::Aliked, Some(sddh)) => {
                if sddh.kernel == 0 || sddh.samples == 0 || b.head_width != 0 {
                    return fail(
                        "backbone.sddh",
                        format!(
                            "an aliked backbone needs kernel and samples positive and backbone.head_width = 0 \
                             (got {sddh:?}, head_width {})",
                            b.head_width
                        ),
                    );
                }
            }
            (BackboneKind::Aliked, None) => return fail("backbone.sddh", "an aliked backbone needs it".into()),
            (kind, Some(_)) => return fail("backbone.sddh", format!("is for aliked backbones, not {kind}")),
            (_, None) => {}
        }
        if self.kenc_widths.contains(&0) {
            return fail("kenc_widths", format!("must be positive: {:?}", self.kenc_widths));
        }
        if self.arm_widths.contains(&0) {
            return fail("arm_widths", format!("must be positive: {:?}", self.arm_widths));
        }
        if self.aux.depth && self.arms == ArmMode::Single {
            return fail("aux.depth", "needs the alpha and beta arms: set arms = \"multi\"".into());
        }
        if !self.match_arm && self.arms == ArmMode::Multi {
            return fail("match_arm", "false (identity) is only allowed for single-arm models".into());
        }
        if (self.aux.overlap || self.aux.depth) && d < 4 {
            return fail("aux", format!("auxiliary heads need descriptor_dim >= 4 (D/4 wide), got {d}"));
        }
        if !(1..=crate::limits::MAX_SINKHORN_ITERATIONS).contains(&self.sinkhorn_iterations) {
            return fail(
                "sinkhorn_iterations",
                format!(
                    "{} must be in 1..={} (the graph unrolls every iteration)",
                    self.sinkhorn_iterations,
                    crate::limits::MAX_SINKHORN_ITERATIONS
                ),
            );
        }
        if !(self.match_threshold.is_finite() && (0.0..1.0).contains(&self.match_threshold)) {
            return fail("match_threshold", format!("must be in [0, 1), got {}", self.match_threshold));
        }
        self.check_size()
    }

    /// Every width and depth within `limits`' caps, and the parameters they imply (counted
    /// from the layout, before any is allocated) within `MAX_PARAMETERS`: a config asking for
    /// more would abort on allocation, or run for minutes, instead of being refused.
    fn check_size(&self) -> Result<()> {
        use crate::limits::{MAX_LAYERS, MAX_MLP_LAYERS, MAX_PARAMETERS, MAX_WIDTH};
        let b = &self.backbone;
        let sddh =
            b.sddh.map_or(vec![], |s| vec![("backbone.sddh.kernel", s.kernel), ("backbone.sddh.samples", s.samples)]);
        let widths = [("descriptor_dim", self.descriptor_dim), ("backbone.head_width", b.head_width)]
            .into_iter()
            .chain(b.widths.iter().map(|&w| ("backbone.widths", w)))
            .chain(self.kenc_widths.iter().map(|&w| ("kenc_widths", w)))
            .chain(self.arm_widths.iter().map(|&w| ("arm_widths", w)))
            .chain(sddh);
        for (field, width) in widths {
            if width > MAX_WIDTH {
                return Err(Error::config(
                    field,
                    format!("{width} is more than {MAX_WIDTH}, the widest a model may be"),
                ));
            }
        }
        let depths =
            [("layers", self.layers.len(), MAX_LAYERS), ("kenc_widths", self.kenc_widths.len(), MAX_MLP_LAYERS)];
        let depths = depths.into_iter().chain([("arm_widths", self.arm_widths.len(), MAX_MLP_LAYERS)]);
        for (field, depth, most) in depths {
            if depth > most {
                return Err(Error::config(field, format!("{depth} layers, more than the {most} a model may have")));
            }
        }
        let parameters = crate::weights::parameter_count_of(self);
        if parameters > MAX_PARAMETERS {
            return Err(Error::config(
                "model config",
                format!(
                    "{parameters} parameters, more than the {MAX_PARAMETERS} a model may have: narrow descriptor_dim, \
                     the widths, or use fewer layers"
                ),
            ));
        }
        Ok(())
    }
}

fn alternating_layers(pairs: usize) -> Vec<LayerKind> {
    (0..pairs).flat_map(|_| [LayerKind::SelfAttention, LayerKind::CrossAttention]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for name in PRESETS {
            let config = ModelConfig::preset(name).unwrap();
            assert_eq!(ModelConfig::from_json(&config.to_json()).unwrap(), config);
        }
    }

    #[test]
    fn superglue_size_has_the_papers_shape() {
        let c = ModelConfig::preset("superglue-size").unwrap();
        assert_eq!((c.descriptor_dim, c.heads, c.layers.len()), (256, 4, 18));
        assert_eq!(c.backbone.widths, [64, 64, 128, 128]);
        assert_eq!(c.kenc_widths, vec![32, 64, 128, 256]);
    }

    #[test]
    fn invalid_configs_are_named() {
        let mut c = ModelConfig::preset("tiny").unwrap();
        c.heads = 5;
        assert!(c.validate().unwrap_err().to_string().contains("heads: 5 must be positive"));
        let mut c = ModelConfig::preset("tiny-single").unwrap();
        c.aux.depth = true;
        assert!(c.validate().unwrap_err().to_string().contains("aux.depth"));
        let err = ModelConfig::from_json(r#"{"descriptor_dim": 3}"#).unwrap_err();
        assert!(err.to_string().contains("missing field"), "{err}");
        let mut json: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        json["colour"] = "blue".into();
        let err = ModelConfig::from_json(&json.to_string()).unwrap_err();
        assert!(err.to_string().contains("unknown field `colour`"), "{err}");
        assert!(ModelConfig::preset("huge").unwrap_err().to_string().contains("huge"));
    }

    #[test]
    fn an_aliked_backbone_needs_its_sddh_head_and_only_it_has_one() {
        let mut c = ModelConfig::preset("tiny").unwrap();
        c.backbone.kind = BackboneKind::Aliked;
        c.backbone.head_width = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("backbone.sddh") && e.contains("needs it"), "{e}");
        c.backbone.sddh = Some(SddhConfig { kernel: 3, samples: 0 });
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("backbone.sddh") && e.contains("positive"), "{e}");
        c.backbone.sddh = Some(SddhConfig { kernel: 3, samples: 16 });
        c.validate().unwrap();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        c.backbone.kind = BackboneKind::Vgg;
        c.backbone.head_width = 128;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("backbone.sddh: is for aliked backbones, not vgg"), "{e}");
        // The other kinds' JSON has no `sddh`.
        assert!(!ModelConfig::preset("tiny").unwrap().to_json().contains("sddh"));
    }

    /// Sizes that would abort on allocation are refused, each by its field, before anything
    /// is allocated; the presets stay well inside.
    #[test]
    fn absurd_sizes_are_refused_by_field() {
        let refused = |change: &dyn Fn(&mut ModelConfig)| {
            let mut c = ModelConfig::preset("tiny").unwrap();
            change(&mut c);
            c.validate().unwrap_err().to_string()
        };
        let e = refused(&|c| c.descriptor_dim = 1_000_000);
        assert!(e.starts_with("descriptor_dim: 1000000 is more than 4096"), "{e}");
        let e = refused(&|c| c.kenc_widths[1] = 1 << 31);
        assert!(e.starts_with("kenc_widths: 2147483648"), "{e}");
        let e = refused(&|c| c.layers = alternating_layers(5_000));
        assert!(e.starts_with("layers: 10000 layers"), "{e}");
        let e = refused(&|c| c.arm_widths = vec![8; 100]);
        assert!(e.starts_with("arm_widths: 100 layers"), "{e}");
        let e = refused(&|c| {
            c.descriptor_dim = 4096;
            c.layers = alternating_layers(32);
        });
        assert!(e.contains("parameters, more than the 268435456"), "{e}");
        for name in PRESETS {
            let c = ModelConfig::preset(name).unwrap();
            assert!(crate::weights::parameter_count_of(&c) < crate::limits::MAX_PARAMETERS / 10, "{name}");
        }
    }
}
