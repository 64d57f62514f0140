//! ALIKED (Zhao et al., 2023; BSD-3-Clause weights): its checkpoints as the `aliked` backbone
//! (design §3b). Every BatchNorm is folded into the convolution before it (eval mode,
//! ε = 1e-5); the names are ALIKED's own under `backbone.`; the rest of the model is
//! initialised or taken from another model.

use std::collections::BTreeMap;
use std::path::Path;

pub use super::backbone::MatcherSource;
use super::backbone::{with_matcher, ImportOptions, Network, StateDict};
use super::pth::{read_pth, PthTensor};
use crate::config::{BackboneConfig, BackboneKind, SddhConfig};
use crate::error::{Error, Result};
use crate::layout::{BackboneLayout, Conv};
use crate::weights::{Param, Weights};

/// The published ALIKED variants: block widths c1..c4, descriptor width, and SDDH's patch
/// side K and samples M.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Variant {
    pub name: &'static str,
    pub widths: [usize; 4],
    pub dim: usize,
    pub kernel: usize,
    pub samples: usize,
}

/// n16rot (trained with rotations) has n16's shapes; shapes alone say n16.
pub const VARIANTS: [Variant; 4] = [
    Variant { name: "t16", widths: [8, 16, 32, 64], dim: 64, kernel: 3, samples: 16 },
    Variant { name: "n16", widths: [16, 32, 64, 128], dim: 128, kernel: 3, samples: 16 },
    Variant { name: "n16rot", widths: [16, 32, 64, 128], dim: 128, kernel: 3, samples: 16 },
    Variant { name: "n32", widths: [16, 32, 64, 128], dim: 128, kernel: 3, samples: 32 },
];

impl Variant {
    pub fn by_name(name: &str) -> Result<Self> {
        super::backbone::variant_by_name(&VARIANTS, |v| v.name, "ALIKED", name)
    }

    pub fn backbone(&self) -> BackboneConfig {
        BackboneConfig {
            kind: BackboneKind::Aliked,
            widths: self.widths,
            head_width: 0,
            sddh: Some(SddhConfig { kernel: self.kernel, samples: self.samples }),
        }
    }

    fn shapes(&self) -> ([usize; 4], usize, usize, usize) {
        (self.widths, self.dim, self.kernel, self.samples)
    }

    /// The first variant whose shapes these tensors have.
    fn infer(tensors: &BTreeMap<String, PthTensor>) -> std::result::Result<Self, String> {
        let dim_of = |name: &str, axis: usize| {
            tensors
                .get(name)
                .and_then(|t| t.shape.get(axis).copied())
                .ok_or_else(|| format!("missing tensor `{name}` (or it has no axis {axis})"))
        };
        let widths = [
            dim_of("block1.conv1.weight", 0)?,
            dim_of("block2.conv1.weight", 0)?,
            dim_of("block3.conv1.regular_conv.weight", 0)?,
            dim_of("block4.conv1.regular_conv.weight", 0)?,
        ];
        let dim = dim_of("desc_head.sf_conv.weight", 0)?;
        let kernel = dim_of("desc_head.offset_conv.0.weight", 3)?;
        let samples = dim_of("desc_head.agg_weights", 0)?;
        let shapes = (widths, dim, kernel, samples);
        VARIANTS.iter().copied().find(|v| v.shapes() == shapes).ok_or_else(|| {
            format!(
                "block widths {widths:?}, descriptor width {dim}, SDDH patch {kernel}, {samples} samples: no ALIKED \
                 variant has these shapes"
            )
        })
    }
}

/// The imported model, and the variant it came from.
pub type Imported = super::backbone::Imported<Variant>;

/// Reads an ALIKED checkpoint and builds a MAN model with it as γ. `variant` is checked
/// against the shapes; n16rot, which shapes cannot tell from n16, is only ever asked for.
pub fn import(pth: &Path, variant: Option<&str>, matcher: MatcherSource) -> Result<Imported> {
    let tensors = read_pth(pth)?;
    let bad = |message: String| Error::weights(pth.display(), message);
    let inferred = Variant::infer(&tensors).map_err(|e| bad(format!("not an ALIKED checkpoint: {e}")))?;
    let variant = match variant {
        None => inferred,
        Some(name) => {
            let asked = Variant::by_name(name)?;
            if asked.shapes() != inferred.shapes() {
                return Err(bad(format!(
                    "asked for ALIKED-{name}, but the shapes are those of ALIKED-{}",
                    inferred.name
                )));
            }
            asked
        }
    };
    let network = format!("ALIKED-{}", variant.name);
    let (config, mut params) = with_matcher(matcher, variant.backbone(), variant.dim, &network)?;
    let layout = BackboneLayout::new(&config);
    params.extend(fold_backbone(&tensors, &layout).map_err(bad)?);
    Ok(Imported { weights: Weights::from_params(config, params)?, variant })
}

/// The ALIKED tensors of one layout conv: its name in ALIKED, and its BatchNorm's, if any.
fn aliked_names(conv: &Conv) -> (String, Option<String>) {
    let name = conv.name.trim_start_matches("backbone.").to_string();
    // blockK.convJ (or its regular_conv) is followed by blockK.bnJ; the offset convs,
    // downsample, conv1..4 and the heads have no BN.
    let parts: Vec<&str> = name.split('.').collect();
    let bn = match parts[..] {
        [block, conv] | [block, conv, "regular_conv"] if block.starts_with("block") => {
            conv.strip_prefix("conv").map(|j| format!("{block}.bn{j}"))
        }
        _ => None,
    };
    (name, bn)
}

/// The backbone's parameters with design §5 names, every BN folded into its conv. Errors name
/// the first missing, unexpected or mis-shaped tensor.
pub fn fold_backbone(
    tensors: &BTreeMap<String, PthTensor>,
    layout: &BackboneLayout,
) -> std::result::Result<BTreeMap<String, Param>, String> {
    let head = layout.descriptor_head().ok_or("not an aliked layout")?;
    let mut dict = StateDict::new(tensors, "ALIKED");
    let dense = layout.convs().into_iter().map(|(conv, _)| conv);
    let mut out = dict.convs(dense.chain([&head.patch_conv, &head.offset_conv, &head.sample_conv]), aliked_names)?;
    let shape = head.agg_shape();
    let agg = dict.take(head.agg_weights.trim_start_matches("backbone."), &shape)?;
    out.insert(head.agg_weights.clone(), Param { shape: shape.to_vec(), data: agg });
    dict.finish()?;
    Ok(out)
}

/// What `man import aliked` makes a model of (`variant`: t16, n16, n16rot or n32; n16rot,
/// whose shapes are n16's, only when asked for).
pub type AlikedImport<'a> = ImportOptions<'a>;

const ALIKED: Network = Network {
    name: "ALIKED",
    citation: "Zhao et al., \"ALIKED: A Lighter Keypoint and Descriptor Extraction Network via Deformable \
               Transformation\", IEEE TIM 2023",
    note: "; its SDDH head gives the descriptors at the keypoints, and its score map the keypoints of \
           `--detector aliked` (DKD)",
};

/// `man import aliked`: the imported model, its license and its card in `dir`; returns a
/// one-line description of what was made.
pub fn import_model_dir(import: &AlikedImport, dir: &Path) -> Result<String> {
    import.write_model_dir(dir, &ALIKED, self::import, |v| v.name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    #[test]
    fn layout_convs_map_to_alikeds_names() {
        let conv = |name: &str| Conv { name: name.into(), inp: 1, out: 1, kernel: 3, bias: true, relu: false };
        let names = |name: &str| aliked_names(&conv(name));
        assert_eq!(names("backbone.block1.conv2"), ("block1.conv2".into(), Some("block1.bn2".into())));
        assert_eq!(
            names("backbone.block3.conv1.regular_conv"),
            ("block3.conv1.regular_conv".into(), Some("block3.bn1".into()))
        );
        assert_eq!(names("backbone.block4.conv2.offset_conv"), ("block4.conv2.offset_conv".into(), None));
        assert_eq!(names("backbone.block2.downsample"), ("block2.downsample".into(), None));
        assert_eq!(names("backbone.conv3"), ("conv3".into(), None));
        assert_eq!(names("backbone.score_head.4"), ("score_head.4".into(), None));
        assert_eq!(names("backbone.desc_head.offset_conv.0"), ("desc_head.offset_conv.0".into(), None));
    }

    /// Each variant gives a valid config whose SDDH head has its K, M and width; n16rot has
    /// n16's shapes. (The import of the real checkpoints is tested in tests/aliked.rs.)
    #[test]
    fn variants_give_their_widths_and_a_valid_config() {
        for v in VARIANTS {
            let mut config = ModelConfig::preset("tiny").unwrap();
            (config.backbone, config.descriptor_dim) = (v.backbone(), v.dim);
            config.validate().unwrap();
            let layout = BackboneLayout::new(&config);
            let head = layout.descriptor_head().unwrap();
            assert_eq!((head.kernel, head.samples, head.dim), (v.kernel, v.samples, v.dim));
        }
        assert_eq!(Variant::by_name("n16rot").unwrap().shapes(), Variant::by_name("n16").unwrap().shapes());
        assert!(Variant::by_name("n64").unwrap_err().to_string().contains("t16, n16, n16rot, n32"));
    }
}
