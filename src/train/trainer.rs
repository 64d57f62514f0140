//! `man train`: the whole MAN (backbone and matcher) trained end to end on generated pairs
//! with AdamW, checkpointed so that a run can stop and resume.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::data::{load_photos, Sample, SampleParams};
use super::frozen::{backbone_params, matcher_params, DescriptorPool, FrozenGamma, PairInput, POOL_FILE};
use super::labels::PairTruth;
use super::loss::{aux_losses, balanced_match_loss, descriptor_loss, match_loss, Losses};
use super::optim::{learning_rate, to_param, AdamW, AdamWConfig, VarParams};
use super::scene::{SceneParams, TexturePool};
use crate::config::ModelConfig;
use crate::eager::man::{image_tensor, Man, Side};
use crate::error::{Error, Result};
use crate::limits::Limits;
use crate::output::write_atomic;
use crate::vision::detect::Detector;
use crate::weights::{read_f32_tensors, write_f32_tensors, Param, Weights};

pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
const CHECKPOINT_KEY: &str = "man.checkpoint";
/// Temperature of the descriptor loss: unit descriptors give logits in [−10, 10].
const DESCRIPTOR_TEMPERATURE: f64 = 0.1;
/// Validation pairs come from their own stream, never seen in training.
const VALIDATION_STREAM: u64 = 0x5EED_0F7E_5700;

/// Everything a training run depends on, in one JSON file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelConfig,
    /// Seeds the initialisation and the sample stream.
    pub seed: u64,
    pub image_width: usize,
    pub image_height: usize,
    /// Keypoints per image.
    pub keypoints: usize,
    pub random_fraction: f64,
    /// The one training detector (`harris`, `shi-tomasi`, `fast`, `grid`).
    pub detector: String,
    pub learning_rate: f64,
    pub warmup_steps: usize,
    /// The cosine schedule ends at this share of the peak rate.
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub validation_every: usize,
    pub validation_pairs: usize,
    pub checkpoint_every: usize,
    /// Folder of photo textures, relative to the working directory; none: procedural only.
    pub textures: Option<PathBuf>,
    pub procedural_textures: usize,
    /// Weight of the descriptor loss on γ (0: the paper's objective only).
    #[serde(default)]
    pub descriptor_loss: f64,
    /// Train the matcher only, on a frozen pretrained γ, with a cached pool of homographic
    /// photo pairs and photo-textured scenes (instead of generated scenes through γ).
    #[serde(default)]
    pub frozen: Option<FrozenGamma>,
    /// Weigh L_match's positives and dustbins half and half (`balanced_match_loss`) instead
    /// of one mean over all terms.
    #[serde(default)]
    pub balanced_match_loss: bool,
    /// The cosine schedule's horizon in steps, fixed with the run, so that resuming it to a
    /// longer `--steps` continues the decay (past the horizon the rate stays at its floor).
    /// None: the horizon is each invocation's `--steps`, and resuming to a longer one
    /// restarts the schedule warm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schedule_steps: Option<usize>,
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let config: Self = serde_json::from_str(&text).map_err(|e| Error::config(path.display(), e.to_string()))?;
        config.model.validate().map_err(|e| Error::config(path.display(), format!("model: {e}")))?;
        config.detector()?;
        let pixels = config.image_width as f64 * config.image_height as f64;
        if pixels > Limits::default().max_megapixels * 1e6 {
            return Err(Error::config(
                path.display(),
                format!(
                    "image_width × image_height = {}x{} is more than {} megapixels",
                    config.image_width,
                    config.image_height,
                    Limits::default().max_megapixels
                ),
            ));
        }
        let positive =
            [("image_width", config.image_width.min(config.image_height) >= 32), ("keypoints", config.keypoints >= 2)];
        if let Some((field, _)) = positive.iter().find(|(_, ok)| !ok) {
            return Err(Error::config(path.display(), format!("`{field}` is too small")));
        }
        if !(0.0..1.0).contains(&config.random_fraction) {
            return Err(Error::config(path.display(), "`random_fraction` must be in [0, 1)"));
        }
        Ok(config)
    }

    fn detector(&self) -> Result<Detector> {
        self.detector.parse().map_err(|e: Error| Error::config("detector", e.to_string()))
    }

    fn sample_params(&self, augment: bool) -> Result<SampleParams> {
        Ok(SampleParams {
            scene: SceneParams { width: self.image_width, height: self.image_height },
            keypoints: self.keypoints,
            random_fraction: self.random_fraction,
            detector: self.detector()?,
            augment,
        })
    }

    /// The pairs' own image size (frozen γ) or the generator's.
    fn size(&self) -> (usize, usize) {
        (self.image_width, self.image_height)
    }

    pub fn texture_pool(&self) -> Result<TexturePool> {
        let photos = match &self.textures {
            Some(dir) => load_photos(dir)?,
            None => Vec::new(),
        };
        if photos.is_empty() && self.procedural_textures == 0 {
            return Err(Error::config("textures", "the training config gives none at all"));
        }
        Ok(TexturePool::new(photos, self.procedural_textures, self.seed))
    }
}

/// Mean losses and match quality over the validation pairs.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Validation {
    pub step: usize,
    pub loss: f64,
    pub matching: f64,
    /// Share of the model's matches that are ground-truth positives.
    pub precision: f64,
    /// Share of the positives the model finds.
    pub recall: f64,
}

/// Progress of one step, for the caller's display.
pub struct StepReport {
    pub step: usize,
    pub total_steps: usize,
    pub loss: f64,
    pub matching: f64,
    pub overlap: Option<f64>,
    pub depth: Option<f64>,
    pub descriptor: Option<f64>,
    pub learning_rate: f64,
    pub pairs_per_second: f64,
}

pub enum Event<'a> {
    Step(&'a StepReport),
    Validation(&'a Validation),
    Checkpoint(&'a Path),
}

/// What a checkpoint carries besides the tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct History {
    pub config: TrainConfig,
    pub step: usize,
    pub elapsed_seconds: f64,
    pub validations: Vec<Validation>,
    /// Mean training loss over each block of `validation_every` steps.
    pub train_loss: Vec<(usize, f64)>,
}

pub struct Trainer {
    pub config: TrainConfig,
    params: VarParams,
    man: Man,
    optimizer: AdamW,
    data: Data,
    pub history: History,
}

/// Where the pairs come from.
enum Data {
    /// Generated scenes, through the trained γ.
    Scenes(TexturePool),
    /// Homographic photo pairs with the frozen γ's descriptors cached.
    Photos(DescriptorPool),
}

/// One pair as the loss sees it.
enum Pair {
    Scene(Box<Sample>),
    Photo(Box<PairInput>),
}

impl Pair {
    fn truth(&self) -> &PairTruth {
        match self {
            Pair::Scene(s) => &s.truth,
            Pair::Photo(p) => &p.truth,
        }
    }
}

impl Trainer {
    /// The run that writes into `out`: a fresh one, or with `resume` the one checkpointed
    /// there. A checkpoint is never overwritten by a fresh run.
    pub fn open(config: TrainConfig, out: &Path, resume: bool) -> Result<Self> {
        let checkpoint = out.join(CHECKPOINT_FILE);
        match (resume, checkpoint.exists()) {
            (true, _) => Self::resume(config, &checkpoint),
            (false, true) => Err(Error::output(
                checkpoint.display(),
                "exists: resume to continue that run, or write the run elsewhere",
            )),
            (false, false) => Self::new(config, out),
        }
    }

    /// A fresh run from the config's seed, writing into `out`.
    pub fn new(config: TrainConfig, out: &Path) -> Result<Self> {
        let mut weights = Weights::init(&config.model, config.seed)?;
        if let Some(frozen) = &config.frozen {
            let mut params: BTreeMap<String, Param> =
                weights.params().map(|(n, p)| (n.to_string(), p.clone())).collect();
            params.extend(backbone_params(frozen, &config.model)?);
            match (&frozen.nearest_neighbour_start, &frozen.matcher_from) {
                (Some(_), Some(_)) => {
                    return Err(Error::config(
                        "frozen",
                        "give `nearest_neighbour_start` or `matcher_from`, not both: they are two starts",
                    ))
                }
                (Some(start), None) => start.apply(&weights.layout, config.model.descriptor_dim, &mut params)?,
                (None, Some(from)) => {
                    let matcher = matcher_params(from, &params)?;
                    params.extend(matcher);
                }
                (None, None) => {}
            }
            weights = Weights::from_params(config.model.clone(), params)?;
        }
        let params = VarParams::from_weights(&weights, &Device::Cpu)?;
        let optimizer = AdamW::new(adamw_config(&config), &params)?;
        let history = History {
            config: config.clone(),
            step: 0,
            elapsed_seconds: 0.0,
            validations: Vec::new(),
            train_loss: Vec::new(),
        };
        Self::assemble(config, params, optimizer, history, out)
    }

    fn assemble(
        config: TrainConfig,
        params: VarParams,
        optimizer: AdamW,
        history: History,
        out: &Path,
    ) -> Result<Self> {
        let man = Man::load(&params, &config.model)?;
        let data = match &config.frozen {
            None => Data::Scenes(config.texture_pool()?),
            Some(frozen) => {
                let weights = Weights::from_params(config.model.clone(), params.to_params()?)?;
                std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
                let cache = out.join(POOL_FILE);
                Data::Photos(DescriptorPool::open(
                    frozen,
                    &weights,
                    config.size(),
                    config.validation_pairs,
                    config.seed,
                    &cache,
                )?)
            }
        };
        Ok(Self { config, params, man, optimizer, data, history })
    }

    /// Continues the run saved in `path`; its config must equal `config`.
    pub fn resume(config: TrainConfig, path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let origin = path.display().to_string();
        let (metadata, mut tensors) = read_f32_tensors(&bytes, &origin)?;
        let history: History = metadata
            .get(CHECKPOINT_KEY)
            .and_then(|h| serde_json::from_str(h).ok())
            .ok_or_else(|| Error::weights(&origin, format!("not a training checkpoint (no `{CHECKPOINT_KEY}`)")))?;
        if history.config != config {
            return Err(Error::config(
                "",
                format!(
                    "{origin} was trained with a different config; resume with the same config file, or start anew"
                ),
            ));
        }
        let mut take = |prefix: &str, names: &[String]| -> Result<BTreeMap<String, Param>> {
            names
                .iter()
                .map(|name| {
                    let key = format!("{prefix}.{name}");
                    tensors
                        .remove(&key)
                        .map(|p| (name.clone(), p))
                        .ok_or_else(|| Error::weights(&origin, format!("missing `{key}`")))
                })
                .collect()
        };
        let names: Vec<String> = Weights::init(&config.model, 0)?.params().map(|(n, _)| n.to_string()).collect();
        let weights = Weights::from_params(config.model.clone(), take("param", &names)?)?;
        let params = VarParams::from_weights(&weights, &Device::Cpu)?;
        let mut optimizer = AdamW::new(adamw_config(&config), &params)?;
        optimizer.step = history.step;
        let (first, second) = (take("adam_m", &names)?, take("adam_v", &names)?);
        for name in &names {
            let tensor = |p: &Param| Tensor::from_slice(&p.data, p.shape.as_slice(), &Device::Cpu);
            optimizer.moments.insert(name.clone(), (tensor(&first[name])?, tensor(&second[name])?));
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        Self::assemble(config, params, optimizer, history, dir)
    }

    pub fn weights(&self) -> Result<Weights> {
        Weights::from_params(self.config.model.clone(), self.params.to_params()?)
    }

    /// Pair `index` of the training stream (a pool pair and a fresh keypoint draw when γ is
    /// frozen) or of the validation stream.
    fn pair(&self, validation: bool, index: u64) -> Result<Pair> {
        match &self.data {
            Data::Scenes(textures) => {
                let params = self.config.sample_params(true)?;
                let seed = if validation { self.config.seed ^ VALIDATION_STREAM } else { self.config.seed };
                Ok(Pair::Scene(Box::new(Sample::generate(&params, textures, seed, index)?)))
            }
            Data::Photos(pool) => {
                let count = if validation { pool.validation.len() } else { pool.train.len() };
                // Epoch by epoch, the pool in a fresh order.
                let epoch = index / count as u64;
                let mut order: Vec<usize> = (0..count).collect();
                order.shuffle(&mut ChaCha8Rng::seed_from_u64(self.config.seed ^ epoch));
                let at = if validation { index as usize % count } else { order[index as usize % count] };
                let draw = self.config.seed.wrapping_mul(0x2545_F491_4F6C_DD1D)
                    ^ index
                    ^ if validation { VALIDATION_STREAM } else { 0 };
                Ok(Pair::Photo(Box::new(pool.input(validation, at, self.config.keypoints, draw))))
            }
        }
    }

    /// Forward and losses of one pair.
    fn losses(&self, pair: &Pair) -> Result<(Losses, Tensor)> {
        let iterations = self.config.model.sinkhorn_iterations;
        let d = self.config.model.descriptor_dim;
        let (descriptors, keypoints, sizes) = match pair {
            Pair::Scene(sample) => {
                let channels = self.man.layout.backbone.input_channels();
                let describe =
                    |i: usize| self.man.describe(&image_tensor(&sample.images[i], channels)?, &sample.keypoints[i]);
                ([describe(0)?, describe(1)?], &sample.keypoints, [sample.images[0].size(), sample.images[1].size()])
            }
            Pair::Photo(input) => {
                let tensor =
                    |i: usize| Tensor::from_slice(&input.descriptors[i], (input.keypoints[i].len(), d), &Device::Cpu);
                ([tensor(0)?, tensor(1)?], &input.keypoints, [input.image_size; 2])
            }
        };
        let truth = pair.truth();
        let sides = [0, 1].map(|i| Side { keypoints: &keypoints[i], image_size: sizes[i] });
        let forward = self.man.forward_matcher(sides, [&descriptors[0], &descriptors[1]], iterations)?;
        let matching = if self.config.balanced_match_loss {
            balanced_match_loss(&forward.log_assignment, &truth.targets)?
        } else {
            match_loss(&forward.log_assignment, &truth.targets)?
        };
        let (overlap, depth) = aux_losses(&forward.aux, truth, &Device::Cpu)?;
        let descriptor = match self.config.descriptor_loss {
            w if w > 0.0 && matches!(pair, Pair::Scene(_)) => {
                let positives = &truth.targets.positives;
                descriptor_loss(&descriptors[0], &descriptors[1], positives, DESCRIPTOR_TEMPERATURE)?
                    .map(|l| l * w)
                    .transpose()?
            }
            _ => None,
        };
        Ok((Losses { matching, overlap, depth, descriptor }, forward.log_assignment))
    }

    /// Trains up to step `total_steps` (the schedule's horizon), checkpointing into `out`.
    /// `report` sees every event; a `Break` from it ends the run after the current step,
    /// with a checkpoint, as an interruption would (the run can be resumed).
    pub fn run(
        &mut self,
        total_steps: usize,
        out: &Path,
        mut report: impl FnMut(Event) -> ControlFlow<()>,
    ) -> Result<()> {
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let c = &self.config;
        let (peak, warmup, floor) = (c.learning_rate, c.warmup_steps, c.final_lr_fraction);
        let horizon = c.schedule_steps.unwrap_or(total_steps);
        let (validation_every, checkpoint_every) = (c.validation_every.max(1), c.checkpoint_every.max(1));
        let started = Instant::now();
        let elapsed_before = self.history.elapsed_seconds;
        let first_step = self.history.step;
        let mut block = Vec::new();
        while self.history.step < total_steps {
            let step = self.history.step;
            let pair = self.pair(false, step as u64)?;
            let (losses, _) = self.losses(&pair)?;
            let total = losses.total()?;
            let lr = learning_rate(step, horizon, peak, warmup, floor);
            self.optimizer.step(&self.params, &total.backward()?, lr)?;
            self.history.step += 1;
            self.history.elapsed_seconds = elapsed_before + started.elapsed().as_secs_f64();
            let scalar = |t: &Tensor| t.to_scalar::<f32>().map(f64::from);
            let loss = scalar(&total)?;
            block.push(loss);
            let mut stop = report(Event::Step(&StepReport {
                step: step + 1,
                total_steps,
                loss,
                matching: scalar(&losses.matching)?,
                overlap: losses.overlap.as_ref().map(scalar).transpose()?,
                depth: losses.depth.as_ref().map(scalar).transpose()?,
                descriptor: losses.descriptor.as_ref().map(scalar).transpose()?,
                learning_rate: lr,
                pairs_per_second: (step + 1 - first_step) as f64 / started.elapsed().as_secs_f64(),
            }))
            .is_break();
            let done = self.history.step == total_steps;
            if self.history.step.is_multiple_of(validation_every) || done {
                self.history.train_loss.push((self.history.step, block.iter().sum::<f64>() / block.len() as f64));
                block.clear();
                let validation = self.validate()?;
                stop |= report(Event::Validation(&validation)).is_break();
                self.history.validations.push(validation);
            }
            if self.history.step.is_multiple_of(checkpoint_every) || done || stop {
                let path = out.join(CHECKPOINT_FILE);
                self.save_checkpoint(&path)?;
                stop |= report(Event::Checkpoint(&path)).is_break();
            }
            if stop {
                break;
            }
        }
        Ok(())
    }

    /// Mean loss, precision and recall of the intersected matches on held-out pairs.
    pub fn validate(&self) -> Result<Validation> {
        let count = self.config.validation_pairs.max(1);
        let mut v = Validation { step: self.history.step, ..Default::default() };
        let (mut correct, mut predicted, mut positives) = (0usize, 0usize, 0usize);
        for index in 0..count {
            let pair = self.pair(true, index as u64)?;
            let (losses, log_assignment) = self.losses(&pair)?;
            v.loss += losses.total()?.to_scalar::<f32>()? as f64 / count as f64;
            v.matching += losses.matching.to_scalar::<f32>()? as f64 / count as f64;
            let truth: std::collections::HashSet<_> = pair.truth().targets.positives.iter().copied().collect();
            let pairs = self.man.matches(&log_assignment)?.pairs();
            correct += pairs.iter().filter(|(i, j, _)| truth.contains(&(*i, *j))).count();
            predicted += pairs.len();
            positives += truth.len();
        }
        v.precision = correct as f64 / predicted.max(1) as f64;
        v.recall = correct as f64 / positives.max(1) as f64;
        Ok(v)
    }

    /// Parameters, AdamW moments and history in one safetensors file, written atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut tensors = BTreeMap::new();
        for (name, p) in self.params.to_params()? {
            let (m, v) = &self.optimizer.moments[&name];
            tensors.insert(format!("adam_m.{name}"), to_param(m)?);
            tensors.insert(format!("adam_v.{name}"), to_param(v)?);
            tensors.insert(format!("param.{name}"), p);
        }
        let history = serde_json::to_string(&self.history).expect("serialisable");
        write_atomic(path, &write_f32_tensors(&tensors, CHECKPOINT_KEY, history)?)
    }
}

impl Trainer {
    /// The trained model as a model directory: weights, config.json, TRAINING.md with the
    /// run's facts, and a MODEL_CARD.md stub when the folder has no card yet.
    pub fn save_model(&self, out: &Path) -> Result<()> {
        let weights = self.weights()?;
        weights.save(&out.join(crate::weights::WEIGHTS_FILE))?;
        write_atomic(&out.join(crate::weights::CONFIG_FILE), weights.config.to_json().as_bytes())?;
        write_atomic(&out.join("TRAINING.md"), training_report(&self.history, weights.parameter_count()).as_bytes())?;
        // A frozen γ's license goes with the weights that hold it (ALIKE's BSD-3).
        let license = self.config.frozen.as_ref().map(|f| f.backbone_from.join("LICENSE")).filter(|l| l.is_file());
        if let Some(license) = &license {
            let text = std::fs::read(license).map_err(|e| Error::io(license, e))?;
            write_atomic(&out.join("LICENSE"), &text)?;
        }
        let card = out.join("MODEL_CARD.md");
        if !card.exists() {
            let mut stub =
                "# Model card\n\nTrained by `man train`; not yet evaluated. See TRAINING.md for the run.\n".to_string();
            if let Some(frozen) = &self.config.frozen {
                stub += &format!(
                    "\nγ is frozen, copied from `{}`{}.\n",
                    frozen.backbone_from.display(),
                    if license.is_some() { "; its license is in LICENSE beside the weights" } else { "" }
                );
            }
            write_atomic(&card, stub.as_bytes())?;
        }
        Ok(())
    }
}

/// The facts of a run, as markdown.
pub fn training_report(history: &History, parameters: usize) -> String {
    let threads = candle_core::utils::get_num_threads();
    let mut text = format!(
        "# Training run\n\nWritten by `man train` (man {}). Config:\n\n```json\n{}\n```\n\n- steps: {} (one generated pair per step)\n- wall time: {:.0} s ({:.2} pairs/s)\n- parameters: {parameters}\n- machine: {} CPU threads available, candle on {threads} threads\n\n| step | train loss (block mean) | val loss | val L_match | val precision | val recall |\n|---|---|---|---|---|---|\n",
        env!("CARGO_PKG_VERSION"),
        serde_json::to_string_pretty(&history.config).expect("serialisable"),
        history.step,
        history.elapsed_seconds,
        history.step as f64 / history.elapsed_seconds.max(1e-9),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    );
    for v in &history.validations {
        let train = history.train_loss.iter().find(|(s, _)| *s == v.step).map_or(f64::NAN, |(_, l)| *l);
        text += &format!(
            "| {} | {train:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            v.step, v.loss, v.matching, v.precision, v.recall
        );
    }
    text
}

fn adamw_config(config: &TrainConfig) -> AdamWConfig {
    AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: config.weight_decay, clip_norm: config.clip_norm }
}
