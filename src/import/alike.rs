//! ALIKE (Zhao et al., 2022; BSD-3-Clause weights): its ALNet checkpoints as the `alike`
//! backbone (design §3a). Every BatchNorm is folded into the convolution before it (eval mode,
//! ε = 1e-5); the rest of the model is initialised or taken from another model.

use std::collections::BTreeMap;
use std::path::Path;

pub use super::backbone::MatcherSource;
use super::backbone::{with_matcher, ImportOptions, Network, StateDict};
use super::pth::{read_pth, PthTensor};
use crate::config::{BackboneConfig, BackboneKind};
use crate::error::{Error, Result};
use crate::layout::{BackboneLayout, Conv};
use crate::weights::{Param, Weights};

/// The published ALIKE variants: block widths c1..c4, descriptor width, and whether the head
/// has its hidden layer `convhead1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Variant {
    pub name: &'static str,
    pub widths: [usize; 4],
    pub dim: usize,
    pub head_hidden: bool,
}

pub const VARIANTS: [Variant; 4] = [
    Variant { name: "t", widths: [8, 16, 32, 64], dim: 64, head_hidden: false },
    Variant { name: "s", widths: [8, 16, 48, 96], dim: 96, head_hidden: false },
    Variant { name: "n", widths: [16, 32, 64, 128], dim: 128, head_hidden: false },
    Variant { name: "l", widths: [32, 64, 128, 128], dim: 128, head_hidden: true },
];

impl Variant {
    pub fn by_name(name: &str) -> Result<Self> {
        super::backbone::variant_by_name(&VARIANTS, |v| v.name, "ALIKE", name)
    }

    pub fn backbone(&self) -> BackboneConfig {
        BackboneConfig {
            kind: BackboneKind::Alike,
            widths: self.widths,
            head_width: if self.head_hidden { self.dim } else { 0 },
            sddh: None,
        }
    }

    /// The variant whose shapes these tensors have.
    fn infer(tensors: &BTreeMap<String, PthTensor>) -> std::result::Result<Self, String> {
        let out_channels = |name: &str| {
            tensors.get(name).and_then(|t| t.shape.first().copied()).ok_or_else(|| format!("missing tensor `{name}`"))
        };
        let widths = [
            out_channels("block1.conv1.weight")?,
            out_channels("block2.conv1.weight")?,
            out_channels("block3.conv1.weight")?,
            out_channels("block4.conv1.weight")?,
        ];
        let dim = out_channels("convhead2.weight")?.saturating_sub(1);
        let head_hidden = tensors.contains_key("convhead1.weight");
        VARIANTS.iter().copied().find(|v| (v.widths, v.dim, v.head_hidden) == (widths, dim, head_hidden)).ok_or_else(
            || format!("block widths {widths:?}, descriptor width {dim}: no ALIKE variant has these shapes"),
        )
    }
}

/// The imported model, and the variant it came from.
pub type Imported = super::backbone::Imported<Variant>;

/// Reads an ALIKE checkpoint and builds a MAN model with it as γ.
pub fn import(pth: &Path, variant: Option<&str>, matcher: MatcherSource) -> Result<Imported> {
    let tensors = read_pth(pth)?;
    let bad = |message: String| Error::weights(pth.display(), message);
    let inferred = Variant::infer(&tensors).map_err(|e| bad(format!("not an ALIKE checkpoint: {e}")))?;
    if let Some(name) = variant {
        let asked = Variant::by_name(name)?;
        if asked != inferred {
            return Err(bad(format!("asked for ALIKE-{name}, but the shapes are those of ALIKE-{}", inferred.name)));
        }
    }
    let network = format!("ALIKE-{}", inferred.name);
    let (config, mut params) = with_matcher(matcher, inferred.backbone(), inferred.dim, &network)?;
    let layout = BackboneLayout::new(&config);
    params.extend(fold_backbone(&tensors, &layout).map_err(bad)?);
    Ok(Imported { weights: Weights::from_params(config, params)?, variant: inferred })
}

/// The ALIKE tensors of one layout conv: its name in ALIKE, and its BatchNorm's, if any.
fn alike_names(conv: &Conv) -> (String, Option<String>) {
    let name = conv.name.trim_start_matches("backbone.").to_string();
    // blockK.convJ is followed by blockK.bnJ; downsample, conv1..4 and the head have no BN.
    let bn = name.split_once(".conv").map(|(block, j)| format!("{block}.bn{j}"));
    (name, bn)
}

/// The backbone's parameters with design §5 names, every BN folded into its conv. Errors name
/// the first missing, unexpected or mis-shaped tensor.
pub fn fold_backbone(
    tensors: &BTreeMap<String, PthTensor>,
    layout: &BackboneLayout,
) -> std::result::Result<BTreeMap<String, Param>, String> {
    let mut dict = StateDict::new(tensors, "ALIKE");
    let out = dict.convs(layout.convs().into_iter().map(|(conv, _)| conv), alike_names)?;
    dict.finish()?;
    Ok(out)
}

/// What `man import alike` makes a model of (`variant`: t, s, n or l).
pub type AlikeImport<'a> = ImportOptions<'a>;

const ALIKE: Network = Network {
    name: "ALIKE",
    citation: "Zhao et al., \"ALIKE: Accurate and Lightweight Keypoint Detection and Descriptor Extraction\", \
               IEEE TMM 2022",
    note: "",
};

/// `man import alike`: the imported model, its license and its card in `dir`; returns a
/// one-line description of what was made.
pub fn import_model_dir(import: &AlikeImport, dir: &Path) -> Result<String> {
    import.write_model_dir(dir, &ALIKE, self::import, |v| v.name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_convs_map_to_alikes_names() {
        let conv = |name: &str| Conv { name: name.into(), inp: 1, out: 1, kernel: 3, bias: true, relu: true };
        assert_eq!(alike_names(&conv("backbone.block3.conv2")), ("block3.conv2".into(), Some("block3.bn2".into())));
        assert_eq!(alike_names(&conv("backbone.block2.downsample")), ("block2.downsample".into(), None));
        assert_eq!(alike_names(&conv("backbone.conv4")), ("conv4".into(), None));
        assert_eq!(alike_names(&conv("backbone.convhead2")), ("convhead2".into(), None));
    }
}
