//! What the backbone importers (`alike`, `aliked`) share: where the matcher of an imported
//! model comes from, a checkpoint's tensors taken with every name and shape checked,
//! BatchNorm folding, and the model written with its license and card.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::pth::{PthTensor, Values};
use crate::config::{BackboneConfig, ModelConfig};
use crate::error::{Error, Result};
use crate::layout::Conv;
use crate::output::write_atomic;
use crate::weights::{check_new_model_dir, load_model_dir, save_model_dir, Param, Weights};

/// BatchNorm's ε in ALIKE and ALIKED (torch's default).
pub const BN_EPS: f32 = 1e-5;

/// Where the matcher (everything after γ) of an imported model comes from.
pub enum MatcherSource<'a> {
    /// A fresh deterministic initialisation of this config's matcher, with D = the variant's.
    Init { config: &'a ModelConfig, seed: u64 },
    /// The matcher of an existing model of the same descriptor width.
    Model(&'a Path),
}

impl<'a> MatcherSource<'a> {
    /// What `man import` asks for: the matcher of `matcher_from`, or else `preset` (named
    /// `preset_name`) initialised with `seed`; with the words that describe it.
    fn for_import(
        preset: &'a ModelConfig,
        preset_name: &str,
        seed: u64,
        matcher_from: Option<&'a Path>,
    ) -> (Self, String) {
        match matcher_from {
            Some(from) => (MatcherSource::Model(from), format!("copied from `{}`", from.display())),
            None => {
                (MatcherSource::Init { config: preset, seed }, format!("`{preset_name}` initialised (seed {seed})"))
            }
        }
    }
}

/// The config of a model with `backbone` as γ (D = `dim`) and the matcher's parameters, as
/// `matcher` gives them; `network` names γ in errors (e.g. `ALIKE-n`).
pub fn with_matcher(
    matcher: MatcherSource,
    backbone: BackboneConfig,
    dim: usize,
    network: &str,
) -> Result<(ModelConfig, BTreeMap<String, Param>)> {
    let (mut config, params) = match matcher {
        MatcherSource::Init { config, seed } => {
            let mut config = config.clone();
            config.backbone = backbone.clone();
            config.descriptor_dim = dim;
            let init = Weights::init(&config, seed)?;
            (config, init.params().map(|(k, v)| (k.to_string(), v.clone())).collect::<BTreeMap<_, _>>())
        }
        MatcherSource::Model(dir) => {
            let other = load_model_dir(dir)?;
            if other.config.descriptor_dim != dim {
                return Err(Error::config(
                    dir.display(),
                    format!(
                        "descriptor_dim = {}, but {network} gives {dim}: the matcher cannot be reused",
                        other.config.descriptor_dim
                    ),
                ));
            }
            let params = other.params().map(|(k, v)| (k.to_string(), v.clone())).collect();
            (other.config.clone(), params)
        }
    };
    config.backbone = backbone;
    let matcher_params = params.into_iter().filter(|(name, _)| !name.starts_with("backbone.")).collect();
    Ok((config, matcher_params))
}

/// A checkpoint's tensors taken one by one, each name and shape checked, and at the end
/// none left untaken. Errors name the tensor; `network` names the checkpoint's network.
pub struct StateDict<'a> {
    tensors: &'a BTreeMap<String, PthTensor>,
    network: &'a str,
    used: BTreeSet<String>,
}

impl<'a> StateDict<'a> {
    pub fn new(tensors: &'a BTreeMap<String, PthTensor>, network: &'a str) -> Self {
        Self { tensors, network, used: BTreeSet::new() }
    }

    /// The f32 values of tensor `name`, which must have `shape`.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> std::result::Result<Vec<f32>, String> {
        let t = self.tensors.get(name).ok_or_else(|| format!("missing tensor `{name}`"))?;
        if t.shape != shape {
            return Err(format!("tensor `{name}` has shape {:?}, {}'s layout needs {shape:?}", t.shape, self.network));
        }
        self.used.insert(name.to_string());
        match &t.values {
            Values::F32(v) => Ok(v.clone()),
            Values::I64(_) => Err(format!("tensor `{name}` holds integers, not floats")),
        }
    }

    /// The parameters of layout conv `conv` from the checkpoint's conv `name`, with the
    /// BatchNorm `bn` after it folded in (which gives it its bias), if it has one.
    fn conv(&mut self, conv: &Conv, name: &str, bn: Option<&str>) -> std::result::Result<Vec<(String, Param)>, String> {
        let shape = [conv.out, conv.inp, conv.kernel, conv.kernel];
        let mut weight = self.take(&format!("{name}.weight"), &shape)?;
        let bias = match (bn, conv.bias) {
            (Some(bn), true) => {
                let c = [conv.out];
                let gamma = self.take(&format!("{bn}.weight"), &c)?;
                let beta = self.take(&format!("{bn}.bias"), &c)?;
                let mean = self.take(&format!("{bn}.running_mean"), &c)?;
                let var = self.take(&format!("{bn}.running_var"), &c)?;
                Some(fold_batch_norm(&mut weight, &gamma, &beta, &mean, &var))
            }
            (None, true) => Some(self.take(&format!("{name}.bias"), &[conv.out])?),
            (_, false) => None,
        };
        let mut out = vec![(conv.name.clone() + ".weight", Param { shape: shape.to_vec(), data: weight })];
        if let Some(bias) = bias {
            out.push((conv.name.clone() + ".bias", Param { shape: vec![conv.out], data: bias }));
        }
        Ok(out)
    }

    /// The parameters of every layout conv of `convs`, from the checkpoint's tensors that
    /// `names` gives for it (its conv's, and its BatchNorm's if any).
    pub fn convs<'c>(
        &mut self,
        convs: impl IntoIterator<Item = &'c Conv>,
        names: fn(&Conv) -> (String, Option<String>),
    ) -> std::result::Result<BTreeMap<String, Param>, String> {
        let mut out = BTreeMap::new();
        for conv in convs {
            let (name, bn) = names(conv);
            out.extend(self.conv(conv, &name, bn.as_deref())?);
        }
        Ok(out)
    }

    /// Fails on the first tensor not taken, but for the training counter `num_batches_tracked`
    /// that every torch BatchNorm carries.
    pub fn finish(self) -> std::result::Result<(), String> {
        let counter_of_used_bn = |k: &str| {
            k.strip_suffix(".num_batches_tracked").is_some_and(|bn| self.used.contains(&format!("{bn}.running_var")))
        };
        match self.tensors.keys().find(|k| !self.used.contains(*k) && !counter_of_used_bn(k)) {
            Some(extra) => Err(format!("unexpected tensor `{extra}`: not part of {}'s network", self.network)),
            None => Ok(()),
        }
    }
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

/// What `man import alike` or `man import aliked` makes a model of.
#[derive(Clone, Copy, Debug)]
pub struct ImportOptions<'a> {
    /// The PyTorch checkpoint.
    pub pth: &'a Path,
    /// The variant's name; inferred from the shapes when `None`, checked against them otherwise.
    pub variant: Option<&'a str>,
    /// The matcher's structure, initialised as `man init` does with `seed`, unless
    /// `matcher_from` gives a model to copy it from.
    pub preset: &'a str,
    pub seed: u64,
    pub matcher_from: Option<&'a Path>,
    /// The weights' license text (default: the LICENSE beside the checkpoint).
    pub license: Option<&'a Path>,
    /// Replace a model already in the output directory.
    pub force: bool,
}

/// A network whose checkpoints `man import <name in lower case>` reads, as its model cards
/// name it.
pub struct Network {
    /// E.g. `ALIKE`; a variant is named `ALIKE-<variant>`.
    pub name: &'static str,
    /// Its paper.
    pub citation: &'static str,
    /// What the card says besides the folded BatchNorms (empty, or a clause of its own).
    pub note: &'static str,
}

/// The variant of `network` (e.g. `ALIKE`) called `name`, among `variants`, which `name_of`
/// names.
pub fn variant_by_name<V: Copy>(variants: &[V], name_of: fn(&V) -> &str, network: &str, name: &str) -> Result<V> {
    variants.iter().copied().find(|v| name_of(v) == name).ok_or_else(|| {
        let known: Vec<&str> = variants.iter().map(name_of).collect();
        Error::Argument(format!("unknown {network} variant `{name}` (known: {})", known.join(", ")))
    })
}

/// An imported model, and the variant its γ came from.
pub struct Imported<V> {
    pub weights: Weights,
    pub variant: V,
}

/// A network's importer: checkpoint, variant asked for (if any) and matcher source → model.
pub type Importer<V> = fn(&Path, Option<&str>, MatcherSource) -> Result<Imported<V>>;

impl ImportOptions<'_> {
    /// `man import`: the model `import` makes written into `dir`, with the license of its γ
    /// and a model card (the variant named by `name_of`); returns a one-line description of
    /// what was made.
    pub fn write_model_dir<V>(
        &self,
        dir: &Path,
        network: &Network,
        import: Importer<V>,
        name_of: fn(&V) -> &str,
    ) -> Result<String> {
        check_new_model_dir(dir, self.force)?;
        let preset = ModelConfig::preset(self.preset)?;
        let (matcher, described) = MatcherSource::for_import(&preset, self.preset, self.seed, self.matcher_from);
        let Imported { weights, variant } = import(self.pth, self.variant, matcher)?;
        let name = format!("{}-{}", network.name, name_of(&variant));
        let license = self.license.map_or_else(|| license_beside(self.pth), Path::to_path_buf);
        let card = card(network, &name, self.pth, &described, &weights);
        save_with_license(&weights, dir, &license, &card, network.name)?;
        Ok(format!("{name} backbone, matcher {described}, {} parameters", weights.parameter_count()))
    }
}

/// The LICENSE beside a checkpoint, which the BSD-3 terms of ALIKE's and ALIKED's weights
/// require to travel with them.
fn license_beside(pth: &Path) -> PathBuf {
    pth.with_file_name("LICENSE")
}

/// Writes a model into `dir` with the license text of its γ (`network`) beside the weights.
fn save_with_license(weights: &Weights, dir: &Path, license: &Path, card: &str, network: &str) -> Result<()> {
    let text = std::fs::read(license).map_err(|e| {
        Error::data(license.display(), format!("{network}'s license must travel with its weights (BSD-3 clause 2)"))
            .caused_by(e)
    })?;
    save_model_dir(dir, weights, card)?;
    write_atomic(&dir.join("LICENSE"), &text)
}

/// The model card of a model whose γ, `name` of `network`, was imported from `pth`.
fn card(network: &Network, name: &str, pth: &Path, matcher: &str, weights: &Weights) -> String {
    format!(
        "# Model card: {name} backbone, {matcher} matcher\n\n\
         - **γ:** {name} ({}), imported from `{}` with every BatchNorm folded into its \
         convolution{}. Its weights are under the BSD-3-Clause license; its text is in \
         `LICENSE` beside these weights, as its clause 2 requires for redistribution.\n\
         - **Matcher:** {matcher}; untrained unless said otherwise below.\n\
         - **Config:** {} parameters, D = {}; the full config is in `config.json`.\n\
         - **Made by:** `man import {}` (man {}).\n",
        network.citation,
        pth.display(),
        network.note,
        weights.parameter_count(),
        weights.config.descriptor_dim,
        network.name.to_lowercase(),
        env!("CARGO_PKG_VERSION"),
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
}
