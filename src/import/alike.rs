//! ALIKE (Zhao et al., 2022; BSD-3-Clause weights): its ALNet checkpoints as the `alike`
//! backbone (SPEC §3a). Every BatchNorm is folded into the convolution before it (eval mode,
//! ε = 1e-5); the rest of the model is initialised or taken from another model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::pth::{read_pth, PthTensor, Values};
use crate::config::{BackboneConfig, BackboneKind, ModelConfig};
use crate::error::{Error, Result};
use crate::layout::{BackboneLayout, Conv};
use crate::output::write_atomic;
use crate::weights::{load_model_dir, save_model_dir, Param, Weights};

/// BatchNorm's ε in ALIKE (torch's default).
pub const BN_EPS: f32 = 1e-5;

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
        let known: Vec<&str> = VARIANTS.iter().map(|v| v.name).collect();
        VARIANTS
            .iter()
            .copied()
            .find(|v| v.name == name)
            .ok_or_else(|| Error::Argument(format!("unknown ALIKE variant `{name}` (known: {})", known.join(", "))))
    }

    pub fn backbone(&self) -> BackboneConfig {
        BackboneConfig {
            kind: BackboneKind::Alike,
            widths: self.widths,
            head_width: if self.head_hidden { self.dim } else { 0 },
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

/// Where the matcher (everything after γ) of an imported model comes from.
pub enum MatcherSource<'a> {
    /// A fresh deterministic initialisation of this config's matcher, with D = the variant's.
    Init { config: &'a ModelConfig, seed: u64 },
    /// The matcher of an existing model of the same descriptor width.
    Model(&'a Path),
}

/// The imported model, and the variant it came from.
pub struct Imported {
    pub weights: Weights,
    pub variant: Variant,
}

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
    let (mut config, matcher_params) = match matcher {
        MatcherSource::Init { config, seed } => {
            let mut config = config.clone();
            config.backbone = inferred.backbone();
            config.descriptor_dim = inferred.dim;
            let init = Weights::init(&config, seed)?;
            (config, init.params().map(|(k, v)| (k.to_string(), v.clone())).collect::<BTreeMap<_, _>>())
        }
        MatcherSource::Model(dir) => {
            let other = load_model_dir(dir)?;
            if other.config.descriptor_dim != inferred.dim {
                return Err(Error::config(
                    dir.display(),
                    format!(
                        "descriptor_dim = {}, but ALIKE-{} gives {}: the matcher cannot be reused",
                        other.config.descriptor_dim, inferred.name, inferred.dim
                    ),
                ));
            }
            let params = other.params().map(|(k, v)| (k.to_string(), v.clone())).collect();
            (other.config.clone(), params)
        }
    };
    config.backbone = inferred.backbone();
    let layout = BackboneLayout::new(&config);
    let mut params: BTreeMap<String, Param> =
        matcher_params.into_iter().filter(|(name, _)| !name.starts_with("backbone.")).collect();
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

/// The backbone's parameters with SPEC §5 names, every BN folded into its conv. Errors name
/// the first missing, unexpected or mis-shaped tensor.
pub fn fold_backbone(
    tensors: &BTreeMap<String, PthTensor>,
    layout: &BackboneLayout,
) -> std::result::Result<BTreeMap<String, Param>, String> {
    let mut used = std::collections::BTreeSet::new();
    let mut take = |name: String, shape: &[usize]| -> std::result::Result<Vec<f32>, String> {
        let t = tensors.get(&name).ok_or_else(|| format!("missing tensor `{name}`"))?;
        if t.shape != shape {
            return Err(format!("tensor `{name}` has shape {:?}, ALIKE's layout needs {shape:?}", t.shape));
        }
        used.insert(name.clone());
        match &t.values {
            Values::F32(v) => Ok(v.clone()),
            Values::I64(_) => Err(format!("tensor `{name}` holds integers, not floats")),
        }
    };
    let mut out = BTreeMap::new();
    for (conv, _) in layout.convs() {
        let (name, bn) = alike_names(conv);
        let shape = [conv.out, conv.inp, conv.kernel, conv.kernel];
        let mut weight = take(format!("{name}.weight"), &shape)?;
        let bias = match (&bn, conv.bias) {
            (Some(bn), true) => {
                let c = [conv.out];
                let gamma = take(format!("{bn}.weight"), &c)?;
                let beta = take(format!("{bn}.bias"), &c)?;
                let mean = take(format!("{bn}.running_mean"), &c)?;
                let var = take(format!("{bn}.running_var"), &c)?;
                Some(fold_batch_norm(&mut weight, &gamma, &beta, &mean, &var))
            }
            (None, true) => Some(take(format!("{name}.bias"), &[conv.out])?),
            (_, false) => None,
        };
        out.insert(conv.name.clone() + ".weight", Param { shape: shape.to_vec(), data: weight });
        if let Some(bias) = bias {
            out.insert(conv.name.clone() + ".bias", Param { shape: vec![conv.out], data: bias });
        }
    }
    // num_batches_tracked is a training counter that every torch BatchNorm carries.
    let counter_of_used_bn =
        |k: &str| k.strip_suffix(".num_batches_tracked").is_some_and(|bn| used.contains(&format!("{bn}.running_var")));
    if let Some(extra) = tensors.keys().find(|k| !used.contains(*k) && !counter_of_used_bn(k)) {
        return Err(format!("unexpected tensor `{extra}`: not part of ALIKE's network"));
    }
    Ok(out)
}

/// Folds an eval-mode BatchNorm into the conv before it: W'[o] = W[o]·s[o] and
/// b'[o] = β[o] − μ[o]·s[o], with s = γ / √(σ² + ε). Returns b'.
pub fn fold_batch_norm(weight: &mut [f32], gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32]) -> Vec<f32> {
    let per_out = weight.len() / gamma.len();
    let scale: Vec<f32> = gamma.iter().zip(var).map(|(g, v)| g / (v + BN_EPS).sqrt()).collect();
    for (o, row) in weight.chunks_mut(per_out).enumerate() {
        row.iter_mut().for_each(|w| *w *= scale[o]);
    }
    (0..gamma.len()).map(|o| beta[o] - mean[o] * scale[o]).collect()
}

/// The LICENSE beside a checkpoint, which ALIKE's BSD-3 terms require to travel with it.
pub fn license_beside(pth: &Path) -> PathBuf {
    pth.with_file_name("LICENSE")
}

/// Writes the imported model into `dir` with ALIKE's license text beside the weights.
pub fn save(imported: &Imported, dir: &Path, license: &Path, card: &str) -> Result<()> {
    let text = std::fs::read(license).map_err(|e| {
        Error::data(license.display(), "ALIKE's license must travel with its weights (BSD-3 clause 2)").caused_by(e)
    })?;
    save_model_dir(dir, &imported.weights, card)?;
    write_atomic(&dir.join("LICENSE"), &text)
}

/// The model card of an imported model.
pub fn card(imported: &Imported, pth: &Path, matcher: &str) -> String {
    format!(
        "# Model card: ALIKE-{v} backbone, {matcher} matcher\n\n\
         - **γ:** ALIKE-{v} (Zhao et al., \"ALIKE: Accurate and Lightweight Keypoint Detection and \
         Descriptor Extraction\", IEEE TMM 2022), imported from `{pth}` with every BatchNorm folded \
         into its convolution. ALIKE's weights are under the BSD-3-Clause license; its text is in \
         `LICENSE` beside these weights, as its clause 2 requires for redistribution.\n\
         - **Matcher:** {matcher}; untrained unless said otherwise below.\n\
         - **Config:** {} parameters, D = {}; the full config is in `config.json`.\n\
         - **Made by:** `man import alike` (man {}).\n",
        imported.weights.parameter_count(),
        imported.variant.dim,
        env!("CARGO_PKG_VERSION"),
        v = imported.variant.name,
        pth = pth.display(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folding_reproduces_conv_then_batch_norm() {
        // One output channel of a 1×1 conv on one input: y = w·x, then BN.
        let (w, x) = (0.5f32, 3.0f32);
        let (gamma, beta, mean, var) = (2.0f32, 0.25f32, 1.0f32, 3.0f32);
        let expected = (w * x - mean) / (var + BN_EPS).sqrt() * gamma + beta;
        let mut weight = vec![w];
        let bias = fold_batch_norm(&mut weight, &[gamma], &[beta], &[mean], &[var]);
        assert!((weight[0] * x + bias[0] - expected).abs() < 1e-6);
    }

    #[test]
    fn layout_convs_map_to_alikes_names() {
        let conv = |name: &str| Conv { name: name.into(), inp: 1, out: 1, kernel: 3, bias: true, relu: true };
        assert_eq!(alike_names(&conv("backbone.block3.conv2")), ("block3.conv2".into(), Some("block3.bn2".into())));
        assert_eq!(alike_names(&conv("backbone.block2.downsample")), ("block2.downsample".into(), None));
        assert_eq!(alike_names(&conv("backbone.conv4")), ("conv4".into(), None));
        assert_eq!(alike_names(&conv("backbone.convhead2")), ("convhead2".into(), None));
    }
}
