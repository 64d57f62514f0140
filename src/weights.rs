//! Weights: one f32 tensor per parameter with the names of design §5, stored as safetensors with
//! the model config in the metadata. The list of expected tensors is derived from the config,
//! so loading checks names and shapes before any model code sees them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Uniform};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::layout::{Conv, GnnLayer, Layout, Mlp};
use crate::output::write_atomic;

/// Metadata key under which the model config is stored in the safetensors header.
pub const CONFIG_KEY: &str = "man.config";
/// File names inside a model directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const CONFIG_FILE: &str = "config.json";

/// The gain of `final_proj` at initialisation. L2-normalised descriptors give features of norm
/// about 1, so the scores f·f/√D would start near 0 and every Sinkhorn row would be flat;
/// this gain gives the initial match logits a spread of order 1 instead.
const FINAL_PROJ_INIT_GAIN: f32 = 2.0;
/// Gain of the last layer of each GNN residual branch: small, so that at initialisation every
/// layer nudges the features instead of compounding their scale over 18 layers.
const RESIDUAL_INIT_GAIN: f32 = 0.1;
/// Initial dustbin score, as in SuperGlue.
const BIN_SCORE_INIT: f32 = 1.0;

/// How a parameter is initialised.
#[derive(Clone, Copy, Debug)]
enum Init {
    /// Uniform with the variance that keeps signal scale through a following ReLU (He).
    Relu,
    /// Uniform with the variance that keeps signal scale through a linear map, times a gain.
    Linear(f32),
    Constant(f32),
}

#[derive(Clone, Debug)]
struct ParamSpec {
    name: String,
    shape: Vec<usize>,
    init: Init,
}

#[derive(Default)]
struct SpecList(Vec<ParamSpec>);

impl SpecList {
    fn push(&mut self, name: String, shape: Vec<usize>, init: Init) {
        self.0.push(ParamSpec { name, shape, init });
    }

    /// A Linear layer: `weight` [out, in], `bias` [out].
    fn linear(&mut self, prefix: &str, out: usize, inp: usize, init: Init) {
        self.push(format!("{prefix}.weight"), vec![out, inp], init);
        self.push(format!("{prefix}.bias"), vec![out], Init::Constant(0.0));
    }

    fn conv(&mut self, conv: &Conv) {
        let init = if conv.relu { Init::Relu } else { Init::Linear(1.0) };
        self.push(format!("{}.weight", conv.name), vec![conv.out, conv.inp, conv.kernel, conv.kernel], init);
        if conv.bias {
            self.push(format!("{}.bias", conv.name), vec![conv.out], Init::Constant(0.0));
        }
    }

    /// An MLP with ReLU between layers; `last` initialises the last layer.
    fn mlp(&mut self, mlp: &Mlp, last: Init) {
        let depth = mlp.depth();
        for (i, (prefix, inp, out)) in mlp.layers().enumerate() {
            self.linear(&prefix, out, inp, if i + 1 == depth { last } else { Init::Relu });
        }
    }
}

/// How many parameters `config` implies, counted from its layout before any is allocated.
pub fn parameter_count_of(config: &ModelConfig) -> u128 {
    let specs = parameter_specs(&Layout::new(config), config.descriptor_dim);
    specs.iter().map(|spec| spec.shape.iter().map(|&d| d as u128).product::<u128>()).sum()
}

/// The parameters a layout implies, in the design's order (backbone, kenc, gnn, final_proj, arms,
/// sinkhorn, aux).
fn parameter_specs(layout: &Layout, d: usize) -> Vec<ParamSpec> {
    let mut specs = SpecList::default();
    for (conv, _) in layout.backbone.convs() {
        specs.conv(conv);
    }
    if let Some(head) = layout.backbone.descriptor_head() {
        for conv in [&head.patch_conv, &head.offset_conv, &head.sample_conv] {
            specs.conv(conv);
        }
        specs.push(head.agg_weights.clone(), head.agg_shape().to_vec(), Init::Linear(1.0));
    }
    specs.mlp(&layout.kenc, Init::Linear(1.0));
    for layer in &layout.gnn {
        for proj in GnnLayer::PROJECTIONS {
            specs.linear(&layer.projection(proj), d, d, Init::Linear(1.0));
        }
        specs.mlp(&layer.mlp, Init::Linear(RESIDUAL_INIT_GAIN));
    }
    specs.linear(&layout.final_proj, d, d, Init::Linear(FINAL_PROJ_INIT_GAIN));
    for (_, mlp) in &layout.arm_mlps {
        specs.mlp(mlp, Init::Linear(1.0));
    }
    for arm in &layout.arms {
        specs.push(arm.bin_score(), vec![], Init::Constant(BIN_SCORE_INIT));
    }
    for head in &layout.aux {
        specs.mlp(&head.mlp, Init::Linear(1.0));
    }
    specs.0
}

/// One parameter tensor, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A model: its config and every parameter the config implies, nothing more.
#[derive(Clone, Debug)]
pub struct Weights {
    pub config: ModelConfig,
    /// The structure `config` implies.
    pub layout: Layout,
    params: BTreeMap<String, Param>,
}

impl Weights {
    /// Sets the match threshold, the one config value that needs no retraining (it only
    /// filters the arms' assignments).
    pub fn set_match_threshold(&mut self, threshold: f32) -> Result<()> {
        let mut config = self.config.clone();
        config.match_threshold = threshold;
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// Deterministic random initialisation from a seed.
    pub fn init(config: &ModelConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = BTreeMap::new();
        let layout = Layout::new(config);
        for spec in parameter_specs(&layout, config.descriptor_dim) {
            let count: usize = spec.shape.iter().product();
            // fan_in: every dimension but the output one (Linear [out, in], Conv [out, in, k, k]).
            let fan_in: usize = spec.shape.iter().skip(1).product::<usize>().max(1);
            let bound = match spec.init {
                Init::Relu => (6.0 / fan_in as f32).sqrt(),
                Init::Linear(gain) => gain * (3.0 / fan_in as f32).sqrt(),
                Init::Constant(_) => 0.0,
            };
            let data = match spec.init {
                Init::Constant(value) => vec![value; count],
                _ => {
                    let dist = Uniform::new_inclusive(-bound, bound).expect("finite bound");
                    (0..count).map(|_| dist.sample(&mut rng)).collect()
                }
            };
            params.insert(spec.name, Param { shape: spec.shape, data });
        }
        Ok(Self { config: config.clone(), layout, params })
    }

    /// Builds weights from named tensors, checking them against what the config implies.
    pub fn from_params(config: ModelConfig, mut given: BTreeMap<String, Param>) -> Result<Self> {
        config.validate()?;
        let mut params = BTreeMap::new();
        let layout = Layout::new(&config);
        for spec in parameter_specs(&layout, config.descriptor_dim) {
            let param =
                given.remove(&spec.name).ok_or_else(|| Error::weights(format!("tensor `{}`", spec.name), "missing"))?;
            if param.shape != spec.shape {
                return Err(Error::weights(
                    "",
                    format!("tensor `{}` has shape {:?}, the config needs {:?}", spec.name, param.shape, spec.shape),
                ));
            }
            if let Some(bad) = param.data.iter().position(|v| !v.is_finite()) {
                return Err(Error::weights(
                    "",
                    format!("tensor `{}` holds a non-finite value at flat index {bad}", spec.name),
                ));
            }
            params.insert(spec.name, param);
        }
        if let Some(extra) = given.keys().next() {
            return Err(Error::weights(format!("unexpected tensor `{extra}`"), "the config has no such parameter"));
        }
        Ok(Self { config, layout, params })
    }

    pub fn get(&self, name: &str) -> &Param {
        self.params.get(name).unwrap_or_else(|| panic!("no parameter `{name}`: model code and config disagree"))
    }

    pub fn get_mut(&mut self, name: &str) -> &mut Param {
        self.params.get_mut(name).unwrap_or_else(|| panic!("no parameter `{name}`: model code and config disagree"))
    }

    pub fn params(&self) -> impl Iterator<Item = (&str, &Param)> {
        self.params.iter().map(|(k, v)| (k.as_str(), v))
    }

    pub fn parameter_count(&self) -> usize {
        self.params.values().map(|p| p.data.len()).sum()
    }

    /// Parses safetensors bytes; `origin` names the source in errors.
    pub fn from_safetensors(bytes: &[u8], origin: &str) -> Result<Self> {
        let bad = |what: String| Error::weights(origin, what);
        let (metadata, given) = read_f32_tensors(bytes, origin)?;
        let config_json = metadata
            .get(CONFIG_KEY)
            .ok_or_else(|| bad(format!("no `{CONFIG_KEY}` entry in the safetensors metadata")))?;
        let config = ModelConfig::from_json(config_json).map_err(|e| bad(e.to_string()))?;
        Self::from_params(config, given).map_err(|e| bad(e.to_string()))
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let config = serde_json::to_string(&self.config).expect("serialisable");
        write_f32_tensors(&self.params, CONFIG_KEY, config)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_safetensors(&bytes, &path.display().to_string())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_safetensors()?)
    }
}

/// f32 tensors and one metadata entry as safetensors bytes. One entry only: safetensors
/// writes the metadata map in hash order, and a single key keeps files byte-for-byte
/// deterministic.
pub fn write_f32_tensors(tensors: &BTreeMap<String, Param>, key: &str, value: String) -> Result<Vec<u8>> {
    let bytes: Vec<(&str, Vec<u8>, &[usize])> = tensors
        .iter()
        .map(|(name, p)| (name.as_str(), p.data.iter().flat_map(|v| v.to_le_bytes()).collect(), p.shape.as_slice()))
        .collect();
    let views = bytes
        .iter()
        .map(|(name, raw, shape)| TensorView::new(Dtype::F32, shape.to_vec(), raw).map(|view| (*name, view)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| Error::weights("tensors", format!("cannot serialise them: {e}")))?;
    safetensors::serialize(views, Some(HashMap::from([(key.to_string(), value)])))
        .map_err(|e| Error::weights("tensors", format!("cannot serialise them: {e}")))
}

/// The metadata and f32 tensors of safetensors bytes; `origin` names the source in errors.
pub fn read_f32_tensors(bytes: &[u8], origin: &str) -> Result<(HashMap<String, String>, BTreeMap<String, Param>)> {
    let bad = |what: String| Error::weights(origin, what);
    let (_, metadata) =
        SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("not a valid safetensors file ({e})")))?;
    let metadata = metadata.metadata().clone().unwrap_or_default();
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("not a valid safetensors file ({e})")))?;
    let mut out = BTreeMap::new();
    for (name, view) in tensors.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(bad(format!("tensor `{name}` is {:?}, expected F32", view.dtype())));
        }
        let data = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        out.insert(name, Param { shape: view.shape().to_vec(), data });
    }
    Ok((metadata, out))
}

/// A model directory: `weights.safetensors` (the truth, config in its metadata), a readable
/// `config.json` copy and a `MODEL_CARD.md`.
pub fn load_model_dir(dir: &Path) -> Result<Weights> {
    if !dir.is_dir() {
        return Err(Error::weights(dir.display(), "not a model directory"));
    }
    let weights = Weights::load(&dir.join(WEIGHTS_FILE))?;
    let config_path = dir.join(CONFIG_FILE);
    if config_path.exists() {
        let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
        let config = ModelConfig::from_json(&text).map_err(|e| Error::config(config_path.display(), e.to_string()))?;
        if config != weights.config {
            return Err(Error::config(
                "",
                format!(
                    "{} disagrees with the config stored in {WEIGHTS_FILE}; the weights file is the \
                 truth: delete or regenerate config.json",
                    config_path.display()
                ),
            ));
        }
    }
    Ok(weights)
}

/// Refuses to write a model into `dir` when one is already there, unless `force`: a trained
/// model's weights, config, card and checkpoint belong together.
pub fn check_new_model_dir(dir: &Path, force: bool) -> Result<()> {
    let weights = dir.join(WEIGHTS_FILE);
    if !force && weights.exists() {
        return Err(Error::output(
            dir.display(),
            format!("already holds a model ({WEIGHTS_FILE}); choose another directory, or pass --force to replace it"),
        ));
    }
    Ok(())
}

/// Writes a model directory atomically file by file; `card` is the MODEL_CARD.md text.
pub fn save_model_dir(dir: &Path, weights: &Weights, card: &str) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    weights.save(&dir.join(WEIGHTS_FILE))?;
    write_atomic(&dir.join(CONFIG_FILE), weights.config.to_json().as_bytes())?;
    write_atomic(&dir.join("MODEL_CARD.md"), card.as_bytes())?;
    Ok(dir.to_path_buf())
}

/// Where a new model's config comes from.
#[derive(Clone, Copy, Debug)]
pub enum ConfigSource<'a> {
    /// One of `config::PRESETS`.
    Preset(&'a str),
    /// A model config JSON file.
    File(&'a Path),
}

impl std::fmt::Display for ConfigSource<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConfigSource::Preset(name) => write!(f, "preset `{name}`"),
            ConfigSource::File(path) => write!(f, "config `{}`", path.display()),
        }
    }
}

/// `man init`: a deterministic random-init model of `source`'s config in `dir` (a model
/// already there is kept unless `force`); returns its parameter count.
pub fn init_model_dir(source: &ConfigSource, seed: u64, force: bool, dir: &Path) -> Result<usize> {
    let config = match source {
        ConfigSource::Preset(name) => ModelConfig::preset(name)?,
        ConfigSource::File(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(*path, e))?;
            ModelConfig::from_json(&text).map_err(|e| Error::config(path.display(), e.to_string()))?
        }
    };
    check_new_model_dir(dir, force)?;
    let weights = Weights::init(&config, seed)?;
    save_model_dir(dir, &weights, &random_init_card(&weights, &source.to_string(), seed))?;
    Ok(weights.parameter_count())
}

/// The model card of a freshly initialised model: it says plainly that it is untrained.
pub fn random_init_card(weights: &Weights, source: &str, seed: u64) -> String {
    format!(
        "# Model card: random initialisation\n\n\
         - **Status:** untrained. The weights are random (seed {seed}); matches from this model \
         carry no meaning beyond exercising the pipeline.\n\
         - **Config:** {source}, {} parameters; the full config is in `config.json` and in the \
         safetensors metadata (`{CONFIG_KEY}`).\n\
         - **Made by:** `man init` (man {}).\n",
        weights.parameter_count(),
        env!("CARGO_PKG_VERSION"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Weights {
        Weights::init(&ModelConfig::preset("tiny").unwrap(), 7).unwrap()
    }

    #[test]
    fn init_is_deterministic_and_seed_dependent() {
        let a = tiny();
        let b = tiny();
        let c = Weights::init(&a.config, 8).unwrap();
        assert_eq!(a.get("gnn.0.q.weight"), b.get("gnn.0.q.weight"));
        assert_ne!(a.get("gnn.0.q.weight"), c.get("gnn.0.q.weight"));
    }

    #[test]
    fn names_follow_the_spec() {
        let w = tiny();
        for name in [
            "backbone.conv1a.weight",
            "backbone.convDb.bias",
            "kenc.0.weight",
            "gnn.3.merge.bias",
            "gnn.0.mlp.1.weight",
            "final_proj.weight",
            "arm.cross.1.bias",
            "sinkhorn.beta.bin_score",
            "aux.depth_b.2.weight",
        ] {
            let _ = w.get(name);
        }
        assert_eq!(w.get("gnn.0.mlp.0.weight").shape, vec![128, 128]);
        assert_eq!(w.get("sinkhorn.match.bin_score").shape, Vec::<usize>::new());
        assert_eq!(w.get("aux.overlap.2.weight").shape, vec![1, 16]);
    }

    #[test]
    fn safetensors_round_trip() {
        let w = tiny();
        let back = Weights::from_safetensors(&w.to_safetensors().unwrap(), "mem").unwrap();
        assert_eq!(back.config, w.config);
        assert!(w.params().zip(back.params()).all(|(a, b)| a == b));
    }

    /// Re-serialises `w`'s tensors after `edit`, with `config_json` as the stored config.
    fn edited(w: &Weights, config_json: &str, edit: impl FnOnce(&mut BTreeMap<String, Param>)) -> Vec<u8> {
        let mut params = w.params.clone();
        edit(&mut params);
        let raw: Vec<(String, Vec<u8>, Vec<usize>)> = params
            .iter()
            .map(|(n, p)| (n.clone(), p.data.iter().flat_map(|v| v.to_le_bytes()).collect(), p.shape.clone()))
            .collect();
        let views = raw.iter().map(|(n, r, s)| (n.as_str(), TensorView::new(Dtype::F32, s.clone(), r).unwrap()));
        let meta = HashMap::from([(CONFIG_KEY.to_string(), config_json.to_string())]);
        safetensors::serialize(views, Some(meta)).unwrap()
    }

    fn load_err(bytes: &[u8]) -> String {
        Weights::from_safetensors(bytes, "model.safetensors").unwrap_err().to_string()
    }

    #[test]
    fn loader_errors_name_the_culprit() {
        let w = tiny();
        let config = serde_json::to_string(&w.config).unwrap();
        let e = load_err(b"\x08\x00\x00\x00\x00\x00\x00\x00garbage!");
        assert!(e.contains("model.safetensors") && e.contains("not a valid safetensors"), "{e}");
        let mut truncated = w.to_safetensors().unwrap();
        truncated.truncate(truncated.len() / 2);
        assert!(load_err(&truncated).contains("not a valid safetensors"));

        let e = load_err(&edited(&w, &config, |p| {
            p.remove("gnn.1.k.bias");
        }));
        assert!(e.contains("tensor `gnn.1.k.bias`: missing"), "{e}");
        let e = load_err(&edited(&w, &config, |p| {
            p.get_mut("final_proj.weight").unwrap().shape = vec![32, 128];
        }));
        assert!(e.contains("`final_proj.weight` has shape [32, 128]") && e.contains("[64, 64]"), "{e}");
        let e = load_err(&edited(&w, &config, |p| {
            p.insert("gnn.99.q.weight".into(), Param { shape: vec![1], data: vec![0.0] });
        }));
        assert!(e.contains("unexpected tensor `gnn.99.q.weight`"), "{e}");
        let e = load_err(&edited(&w, &config, |p| {
            p.get_mut("kenc.0.bias").unwrap().data[3] = f32::NAN;
        }));
        assert!(e.contains("`kenc.0.bias` holds a non-finite value"), "{e}");
        let e = load_err(&edited(&w, &config.replace("\"heads\":4", "\"heads\":3"), |_| {}));
        assert!(e.contains("heads: 3 must be positive"), "{e}");
        let e = load_err(&edited(&w, "{}", |_| {}));
        assert!(e.contains("model config: invalid JSON"), "{e}");
    }

    #[test]
    fn model_dirs_round_trip_and_reject_a_disagreeing_config() {
        let dir = tempfile::tempdir().unwrap();
        let w = tiny();
        save_model_dir(dir.path(), &w, "card").unwrap();
        assert_eq!(load_model_dir(dir.path()).unwrap().config, w.config);
        let mut other = w.config.clone();
        other.match_threshold = 0.5;
        std::fs::write(dir.path().join(CONFIG_FILE), other.to_json()).unwrap();
        let e = load_model_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("config.json disagrees"), "{e}");
        let e = load_model_dir(&dir.path().join("nope")).unwrap_err().to_string();
        assert!(e.contains("nope: not a model directory"), "{e}");
    }
}
