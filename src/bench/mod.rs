//! `man bench`: inference speed measured side by side in one process, so that ratios are
//! meaningful on a noisy machine. Every case runs once to warm up, then `repeats` times in
//! rounds with the cases it is compared with (`rounds`); the machine's practical limit is
//! faer's f32 matmul rate on the same threads, in the same run.

pub mod pipeline;
mod rounds;

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::{ArmMode, ModelConfig};
use crate::error::Result;
use crate::graph::sinkhorn::SinkhornForm;
use crate::graph::{build_graph, encode, flops, ExportOptions, GraphKind};
use crate::image::Image;
use crate::layout::Layout;
use crate::runtime::{Model, NodeTime, OrtOptimisation, RuntimeKind, RuntimeOptions};
use crate::weights::Weights;
use rounds::{in_rounds, Budget, Timed};

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub presets: Vec<String>,
    pub keypoints: Vec<usize>,
    pub images: Vec<(usize, usize)>,
    pub iterations: usize,
    pub repeats: usize,
    pub threads: usize,
    pub runtimes: Vec<RuntimeKind>,
    /// ALIKE variants (t, s, n, l) whose backbones are timed beside the presets' VGG ones.
    pub alike: Vec<String>,
    /// Time only the backbone graphs (no matcher or full graphs).
    pub backbones_only: bool,
    /// Profile this model directory's graphs (as `man match` builds them) instead of the
    /// presets' and ALIKE variants'.
    pub model: Option<std::path::PathBuf>,
    /// Bytes of memory the runtimes' engines may hold at once; `None`: what this process holds
    /// and the machine has available when the bench starts.
    pub memory: Option<u64>,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct Timing {
    /// The first run, which pays for optimising a plan for a new shape.
    pub first_ms: f64,
    pub median_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
}

/// Serialises a value by its `Display` (the typed keys below print as their names).
fn by_name<T: std::fmt::Display, S: serde::Serializer>(value: &T, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.collect_str(value)
}

#[derive(Clone, Debug, Serialize)]
pub struct Row {
    #[serde(serialize_with = "by_name")]
    pub graph: GraphKind,
    pub preset: String,
    pub arms: &'static str,
    #[serde(serialize_with = "by_name")]
    pub sinkhorn: SinkhornForm,
    pub iterations: usize,
    #[serde(serialize_with = "by_name")]
    pub runtime: RuntimeKind,
    /// tract with our faer kernels (`src/runtime/kernels.rs`; never for onnxruntime).
    pub kernels: bool,
    /// onnxruntime at optimisation level EXTENDED instead of ALL (no layout transforms).
    pub ort_extended: bool,
    pub keypoints: usize,
    pub image: Option<[usize; 2]>,
    pub time: Timing,
    pub gflop: f64,
    pub gflops_per_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Ratio {
    pub name: String,
    /// Of the cases' median times.
    pub value: f64,
    /// Of their fastest runs: a machine's noise only ever slows a run down, so the fastest
    /// runs are the steadier estimate of what the code costs, the medians of what a user meets.
    pub fastest: f64,
}

impl Ratio {
    /// The ratios `derive` gives of the median times and of the fastest runs, paired by name.
    fn of_both(derive: impl Fn(fn(&Timing) -> f64) -> Vec<(String, f64)>) -> Vec<Ratio> {
        let fastest = derive(|t| t.min_ms);
        let medians = derive(|t| t.median_ms);
        let fastest_of = |name: &str| fastest.iter().find(|(n, _)| n == name).map(|&(_, v)| v);
        medians
            .into_iter()
            .filter_map(|(name, value)| Some(Ratio { fastest: fastest_of(&name)?, name, value }))
            .collect()
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub threads: usize,
    /// The vector instructions of our kernels (`man_simd::level`: the CPU's, or `MAN_SIMD`'s).
    pub simd: String,
    pub sgemm_gflops_per_s: f64,
    pub rows: Vec<Row>,
    pub ratios: Vec<Ratio>,
    /// How the cases were timed where not all side by side.
    pub notes: Vec<String>,
}

/// An image size written `WxH` (e.g. `640x480`) as (W, H).
pub fn parse_image_size(text: &str) -> Result<(usize, usize)> {
    let parsed = text.split_once('x').and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)));
    match parsed {
        Some((w, h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(crate::error::Error::Argument(format!("`{text}` is not an image size WxH, e.g. 640x480"))),
    }
}

impl Timing {
    /// From a first run and the runs after it (at least one).
    fn of_samples(samples: &[f64]) -> Self {
        let mut times = samples[1..].to_vec();
        times.sort_by(f64::total_cmp);
        Timing {
            first_ms: samples[0],
            median_ms: times[times.len() / 2],
            min_ms: times[0],
            max_ms: times[times.len() - 1],
        }
    }
}

/// `run` once to warm up (plan building and caches), then `repeats` times (at least once).
fn time(repeats: usize, mut run: impl FnMut() -> Result<()>) -> Result<Timing> {
    let mut samples = Vec::with_capacity(repeats + 1);
    for _ in 0..=repeats.max(1) {
        let start = Instant::now();
        run()?;
        samples.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Timing::of_samples(&samples))
}

/// The vector instructions our kernels use here, as the reports name them.
pub fn simd_level() -> String {
    format!("{:?}", man_simd::level()).to_lowercase()
}

/// faer's f32 matmul rate on 1024³ with `threads` threads, in GFLOP/s.
pub fn sgemm_rate(threads: usize, repeats: usize) -> Result<f64> {
    let n = 1024;
    let a = faer::Mat::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1);
    let b = faer::Mat::<f32>::from_fn(n, n, |i, j| ((i * 5 + j) % 13) as f32 * 0.1);
    let mut c = faer::Mat::<f32>::zeros(n, n);
    let par = if threads > 1 { faer::Par::rayon(threads) } else { faer::Par::Seq };
    let t = time(repeats, || {
        faer::linalg::matmul::matmul(&mut c, faer::Accum::Replace, &a, &b, 1.0, par);
        Ok(())
    })?;
    Ok(2.0 * (n * n * n) as f64 / (t.median_ms * 1e-3) / 1e9)
}

fn keypoints(count: usize, (w, h): (usize, usize), rng: &mut ChaCha8Rng) -> Vec<[f32; 2]> {
    (0..count).map(|_| [rng.random_range(0.0..w as f32 - 1.0), rng.random_range(0.0..h as f32 - 1.0)]).collect()
}

#[derive(Clone)]
struct Case<'a> {
    weights: &'a Weights,
    preset: &'a str,
    form: SinkhornForm,
    iterations: usize,
    runtime: RuntimeKind,
    kernels: bool,
    ort: OrtOptimisation,
}

/// How each runtime is also run in the main configuration: tract with our kernels,
/// onnxruntime without its layout transforms.
pub(crate) fn variants(runtime: RuntimeKind) -> [(bool, OrtOptimisation); 2] {
    match runtime {
        RuntimeKind::Tract => [(false, OrtOptimisation::All), (true, OrtOptimisation::All)],
        RuntimeKind::Ort => [(false, OrtOptimisation::All), (false, OrtOptimisation::Extended)],
    }
}

impl<'a> Case<'a> {
    /// What `profile` runs: tract (kernels as `MAN_TRACT_KERNELS` says), scaling Sinkhorn.
    fn profiled(weights: &'a Weights, preset: &'a str, iterations: usize) -> Self {
        Case {
            weights,
            kernels: crate::runtime::kernels::enabled(),
            preset,
            form: SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK },
            iterations,
            runtime: RuntimeKind::Tract,
            ort: OrtOptimisation::All,
        }
    }

    /// The runtime as the table names it.
    fn label(&self) -> String {
        runtime_label(self.runtime, self.kernels, self.ort == OrtOptimisation::Extended)
    }

    fn model(&self, graph: GraphKind, threads: usize) -> Result<Model> {
        let mut options = ExportOptions::new(graph);
        options.sinkhorn_iterations = Some(self.iterations);
        options.sinkhorn_form = self.form;
        let bytes = encode(&build_graph(self.weights, &options)?);
        let runtime =
            RuntimeOptions::new(self.runtime, threads).with_tract_kernels(self.kernels).with_ort_optimisation(self.ort);
        Model::from_bytes(&bytes, "bench graph", &runtime)
    }

    fn row(&self, graph: GraphKind, keypoints: usize, image: Option<[usize; 2]>, time: Timing, flop: u64) -> Row {
        let arms = match self.weights.config.arms {
            ArmMode::Single => "single",
            ArmMode::Multi => "multi",
        };
        Row {
            graph,
            preset: self.preset.to_string(),
            arms,
            sinkhorn: self.form,
            iterations: self.iterations,
            runtime: self.runtime,
            kernels: self.kernels,
            ort_extended: self.ort == OrtOptimisation::Extended,
            keypoints,
            image,
            time,
            gflop: flop as f64 / 1e9,
            gflops_per_s: flop as f64 / (time.median_ms * 1e-3) / 1e9,
        }
    }
}

/// As progress and notes name a case (a backbone's Sinkhorn fields are those of its weights'
/// matcher, unused).
impl std::fmt::Display for Case<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{} {} ({}, T={})", self.preset, self.label(), self.form, self.iterations)
    }
}

pub(crate) fn runtime_label(runtime: RuntimeKind, kernels: bool, ort_extended: bool) -> String {
    match (kernels, ort_extended) {
        (true, _) => "tract+faer".into(),
        (_, true) => "ort-ext".into(),
        _ => runtime.to_string(),
    }
}

fn matcher_flops(weights: &Weights, k: usize, iterations: usize, form: SinkhornForm) -> u64 {
    let (layout, d) = (&weights.layout, weights.config.descriptor_dim);
    flops::matcher_without_sinkhorn(layout, d, k, k) + flops::sinkhorn(layout, k, k, iterations, form)
}

/// Runs every case and derives the ratios the speed goals are stated in. The cases a ratio
/// compares are timed in the same rounds (`rounds`): a preset's matchers (both arm modes, every
/// runtime, form and iteration count) at each keypoint count, its full graphs at each image
/// size, and all backbones at each image size.
pub fn run(options: &BenchOptions, progress: &dyn Fn(&str)) -> Result<BenchReport> {
    options.runtimes.iter().try_for_each(|&r| crate::runtime::check_available(r))?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut timer = Timer { options, memory: Budget::new(options.memory), notes: Vec::new(), progress };
    let mut rows = Vec::new();
    let scaling = SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK };
    let sgemm = sgemm_rate(options.threads, options.repeats)?;
    // Each preset's weights, built once for its multi-arm graphs and its backbone.
    let vggs = options
        .presets
        .iter()
        .map(|p| Ok((p.clone(), Weights::init(&ModelConfig::preset(p)?, 0)?)))
        .collect::<Result<Vec<_>>>()?;
    for (preset, multi) in vggs.iter().filter(|_| !options.backbones_only) {
        let arms_presets = [preset.clone(), format!("{preset}-single")];
        let single = Weights::init(&ModelConfig::preset(&arms_presets[1])?, 0)?;
        let weights = [multi, &single];
        // Ordered so that the cases a ratio compares run close together in a round: the arm
        // modes innermost, then the runtime's variant.
        let (mut matchers, mut fulls) = (Vec::new(), Vec::new());
        for &runtime in &options.runtimes {
            for form in [scaling, SinkhornForm::Log] {
                // Sinkhorn's share is read off the difference to a 1-iteration graph.
                for iterations in [options.iterations, 1] {
                    if iterations == 1 && form == SinkhornForm::Log {
                        continue;
                    }
                    // The runtime's variant too, side by side, in the main configuration (and
                    // tract's kernels in the 1-iteration graph, for their Sinkhorn share).
                    let both = form == scaling && (iterations > 1 || runtime == RuntimeKind::Tract);
                    for (kernels, ort) in variants(runtime).into_iter().take(if both { 2 } else { 1 }) {
                        for (weights, preset) in weights.into_iter().zip(&arms_presets) {
                            matchers.push(Case { weights, preset, form, iterations, runtime, kernels, ort });
                        }
                    }
                }
            }
            for (kernels, ort) in variants(runtime) {
                let (form, iterations) = (scaling, options.iterations);
                for (weights, preset) in weights.into_iter().zip(&arms_presets) {
                    fulls.push(Case { weights, preset, form, iterations, runtime, kernels, ort });
                }
            }
        }
        let d = weights[0].config.descriptor_dim;
        let mut timed = timer.timed_at(
            (&format!("matchers {preset}"), &matchers, &options.keypoints),
            |case| case.model(GraphKind::Matcher, options.threads)?.into_matcher(),
            |k| {
                let kp = [keypoints(k, (640, 480), &mut rng), keypoints(k, (640, 480), &mut rng)];
                Ok((kp, (0..k * d).map(|_| rng.random_range(-1.0..1.0)).collect::<Vec<f32>>()))
            },
            |model, (kp, desc)| {
                model.match_descriptors([&kp[0], &kp[1]], [desc, desc], [(640.0, 480.0); 2]).map(|_| ())
            },
            |case, k, time| {
                let flop = matcher_flops(case.weights, k, case.iterations, case.form);
                case.row(GraphKind::Matcher, k, None, time, flop)
            },
        )?;
        let k = 1024;
        timed.extend(timer.timed_at(
            (&format!("full graphs {preset}"), &fulls, &options.images),
            |case| case.model(GraphKind::Full, options.threads)?.into_full(),
            |(w, h)| {
                Ok((random_image((w, h), &mut rng)?, [keypoints(k, (w, h), &mut rng), keypoints(k, (w, h), &mut rng)]))
            },
            |model, (image, kp)| model.match_images([image, image], [&kp[0], &kp[1]]).map(|_| ()),
            |case, (w, h), time| {
                let weights = case.weights;
                let flop =
                    2 * flops::backbone(&weights.layout, h, w) + matcher_flops(weights, k, case.iterations, case.form);
                case.row(GraphKind::Full, k, Some([w, h]), time, flop)
            },
        )?);
        // The table gives each arm mode's rows together, in the cases' order otherwise.
        timed.sort_by_key(|r| (r.graph != GraphKind::Matcher, r.preset != *preset));
        rows.extend(timed);
    }
    let alikes = options
        .alike
        .iter()
        .map(|name| Ok((format!("alike-{name}"), alike_weights(name)?)))
        .collect::<Result<Vec<_>>>()?;
    let cases: Vec<Case> = vggs
        .iter()
        .chain(&alikes)
        .flat_map(|(name, weights)| {
            let variants = options.runtimes.iter().flat_map(|&r| variants(r).map(move |v| (r, v)));
            variants.map(move |(runtime, (kernels, ort))| Case {
                weights,
                preset: name,
                form: scaling,
                iterations: 1,
                runtime,
                kernels,
                ort,
            })
        })
        .collect();
    rows.extend(timer.timed_at(
        ("backbones", &cases, &options.images),
        |case| case.model(GraphKind::Backbone, options.threads)?.into_backbone(),
        |size| random_image(size, &mut rng),
        |model, image| model.dense(image).map(|_| ()),
        |case, (w, h), time| {
            let flop = flops::backbone(&case.weights.layout, h, w);
            case.row(GraphKind::Backbone, 0, Some([w, h]), time, flop)
        },
    )?);
    let ratios = Ratio::of_both(|stat| ratios(&rows, options, sgemm, stat));
    Ok(BenchReport {
        threads: options.threads,
        simd: simd_level(),
        sgemm_gflops_per_s: sgemm,
        rows,
        ratios,
        notes: timer.notes,
    })
}

/// What every round robin of one bench shares: its options, the memory its engines may take,
/// the notes they leave for the report, and where progress goes.
struct Timer<'a> {
    options: &'a BenchOptions,
    memory: Budget,
    notes: Vec<String>,
    progress: &'a dyn Fn(&str),
}

impl Timer<'_> {
    /// The rows of `cases`' graphs (each loaded by `load`) at each of `sizes` (keypoint counts
    /// or image sizes), timed in rounds: on what `draw` draws for a size, run by `run`, a row
    /// made by `row` of the case, the size and its timing.
    fn timed_at<S: Copy, G, I>(
        &mut self,
        (title, cases, sizes): (&str, &[Case], &[S]),
        load: impl Fn(&Case) -> Result<G>,
        mut draw: impl FnMut(S) -> Result<I>,
        run: impl Fn(&G, &I) -> Result<()>,
        row: impl Fn(&Case, S, Timing) -> Row,
    ) -> Result<Vec<Row>> {
        let (options, memory, progress) = (self.options, self.memory, self.progress);
        let mut rows = Vec::new();
        // A round runs every size of a part, so a part's plans must all stay in tract's cache.
        let parts: Vec<&[S]> = sizes.chunks(crate::runtime::tract::MAX_PLANS).collect();
        for (part, sizes) in parts.iter().enumerate() {
            let inputs = sizes.iter().map(|&size| draw(size)).collect::<Result<Vec<_>>>()?;
            let title = match parts.len() {
                1 => title.to_string(),
                n => format!("{title} (part {} of {n})", part + 1),
            };
            let run = |graph: &G, stage: usize| run(graph, &inputs[stage]);
            let rounds = in_rounds(cases, sizes.len(), options.repeats, memory, &load, run, (&title, progress))?;
            self.notes.extend(rounds.note(&title));
            for Timed { case, samples } in &rounds.timed {
                for (&size, samples) in sizes.iter().zip(samples) {
                    rows.push(row(case, size, Timing::of_samples(samples)));
                }
            }
        }
        Ok(rows)
    }
}

/// Random weights of ALIKE variant `name`'s published shapes (with a `tiny` matcher).
fn alike_weights(name: &str) -> Result<Weights> {
    let variant = crate::import::alike::Variant::by_name(name)?;
    let mut config = ModelConfig::preset("tiny")?;
    (config.backbone, config.descriptor_dim) = (variant.backbone(), variant.dim);
    Weights::init(&config, 0)
}

/// The goals' ratios of the rows' times as `stat` takes them from a timing.
fn ratios(rows: &[Row], options: &BenchOptions, sgemm: f64, stat: fn(&Timing) -> f64) -> Vec<(String, f64)> {
    // A matcher row by its case; `variant` picks tract's kernels or onnxruntime's EXTENDED.
    let find_with = |preset: &str, form: SinkhornForm, runtime: RuntimeKind, iterations: usize, k: usize, variant| {
        rows.iter()
            .find(|r| {
                r.graph == GraphKind::Matcher
                    && r.preset == preset
                    && r.sinkhorn == form
                    && r.runtime == runtime
                    && r.iterations == iterations
                    && r.keypoints == k
                    && (r.kernels || r.ort_extended) == variant
            })
            .map(|r| stat(&r.time))
    };
    let find = |preset: &str, form, runtime, iterations, k| find_with(preset, form, runtime, iterations, k, false);
    let full = |preset: &str, runtime: RuntimeKind, image: [usize; 2], variant: bool| {
        rows.iter()
            .find(|r| {
                r.graph == GraphKind::Full
                    && r.preset == preset
                    && r.runtime == runtime
                    && r.image == Some(image)
                    && (r.kernels || r.ort_extended) == variant
            })
            .map(|r| stat(&r.time))
    };
    let scaling = SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK };
    let (tract, ort) = (RuntimeKind::Tract, RuntimeKind::Ort);
    let t = options.iterations;
    let mut out = Vec::new();
    let mut push = |name: String, value: Option<f64>| {
        if let Some(value) = value {
            out.push((name, value));
        }
    };
    // A backbone row; `variant` as for `find_with`.
    let backbone = |preset: &str, runtime: RuntimeKind, image: [usize; 2], variant: bool| {
        rows.iter()
            .find(|r| {
                r.graph == GraphKind::Backbone
                    && r.preset == preset
                    && r.runtime == runtime
                    && r.image == Some(image)
                    && (r.kernels || r.ort_extended) == variant
            })
            .map(|r| stat(&r.time))
    };
    let alikes: Vec<String> = options.alike.iter().map(|v| format!("alike-{v}")).collect();
    for &(w, h) in &options.images {
        let image = [w, h];
        for alike in &alikes {
            for preset in &options.presets {
                for runtime in [tract, ort] {
                    push(
                        format!("{alike} / {preset} (vgg) backbone, {runtime}, {w}x{h}"),
                        backbone(alike, runtime, image, false)
                            .zip(backbone(preset, runtime, image, false))
                            .map(|(a, b)| a / b),
                    );
                }
            }
        }
        for name in options.presets.iter().chain(&alikes) {
            let ort_time = backbone(name, ort, image, false);
            push(
                format!("{name} backbone tract/ort, {w}x{h}"),
                backbone(name, tract, image, false).zip(ort_time).map(|(a, b)| a / b),
            );
            push(
                format!("{name} backbone tract with faer kernels/ort, {w}x{h}"),
                backbone(name, tract, image, true).zip(ort_time).map(|(a, b)| a / b),
            );
        }
    }
    for preset in &options.presets {
        for &(w, h) in &options.images {
            let image = [w, h];
            let ort_full = full(preset, ort, image, false);
            push(
                format!("{preset} full graph tract/ort, {w}x{h}"),
                full(preset, tract, image, false).zip(ort_full).map(|(a, b)| a / b),
            );
            push(
                format!("{preset} full graph tract with faer kernels/ort, {w}x{h}"),
                full(preset, tract, image, true).zip(ort_full).map(|(a, b)| a / b),
            );
            push(
                format!("{preset} full graph ort EXTENDED/ALL, {w}x{h}"),
                full(preset, ort, image, true).zip(ort_full).map(|(a, b)| a / b),
            );
        }
        let single = format!("{preset}-single");
        for &k in &options.keypoints {
            let multi_s = find(preset, scaling, tract, t, k);
            push(
                format!("{preset} tract/ort, multi, scaling, {k} kp"),
                multi_s.zip(find(preset, scaling, ort, t, k)).map(|(a, b)| a / b),
            );
            let faer = find_with(preset, scaling, tract, t, k, true);
            push(
                format!("{preset} tract with/without faer kernels, multi, scaling, {k} kp"),
                faer.zip(multi_s).map(|(a, b)| a / b),
            );
            push(
                format!("{preset} tract with faer kernels/ort, multi, scaling, {k} kp"),
                faer.zip(find(preset, scaling, ort, t, k)).map(|(a, b)| a / b),
            );
            push(
                format!("{preset} ort EXTENDED/ALL, multi, scaling, {k} kp"),
                find_with(preset, scaling, ort, t, k, true).zip(find(preset, scaling, ort, t, k)).map(|(a, b)| a / b),
            );
            push(
                format!("{preset} log/scaling Sinkhorn, tract, multi, {k} kp"),
                find(preset, SinkhornForm::Log, tract, t, k).zip(multi_s).map(|(a, b)| a / b),
            );
            let config = ModelConfig::preset(preset).ok();
            for kernels in [false, true] {
                let label = if kernels { "tract with faer kernels" } else { "tract" };
                let (multi, one) = (
                    find_with(preset, scaling, tract, t, k, kernels),
                    find_with(preset, scaling, tract, 1, k, kernels),
                );
                push(
                    format!("{preset} multi/single arm, {label}, scaling, {k} kp"),
                    multi.zip(find_with(&single, scaling, tract, t, k, kernels)).map(|(a, b)| a / b),
                );
                push(
                    format!("{preset} Sinkhorn share of matcher time, {label}, scaling, {k} kp"),
                    multi.zip(one).map(|(full, one)| (full - one) / full),
                );
                push(
                    format!("{preset} matcher without Sinkhorn GFLOP/s / sgemm GFLOP/s, {label}, {k} kp"),
                    config.as_ref().zip(one).map(|(c, ms)| {
                        let flop = flops::matcher_without_sinkhorn(&Layout::new(c), c.descriptor_dim, k, k);
                        flop as f64 / (ms * 1e-3) / 1e9 / sgemm
                    }),
                );
            }
        }
    }
    out
}

/// Where one tract run of a graph goes: node times summed by spec component (the node's
/// top-level scope) and by tract operator.
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    /// What ran: the multi-arm matcher graph at K keypoints, or the backbone graph at W×H.
    pub case: String,
    pub preset: String,
    pub total_ms: f64,
    pub by_component: Vec<(String, f64)>,
    pub by_op: Vec<(String, f64)>,
    /// The costliest nodes: (node, operator, ms).
    pub slowest: Vec<(String, String, f64)>,
}

/// Profiles the tract matcher graph (scaling form) for each preset and keypoint count, and the
/// backbone graph for each image size; or, with `options.model`, that model's graphs at its own
/// Sinkhorn iterations.
pub fn profile(options: &BenchOptions, progress: &dyn Fn(&str)) -> Result<Vec<Profile>> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut profiles = Vec::new();
    if let Some(dir) = &options.model {
        let weights = crate::weights::load_model_dir(dir)?;
        let label = dir.display().to_string();
        let case = Case::profiled(&weights, &label, weights.config.sinkhorn_iterations);
        profiles.extend(profile_matcher(&case, options, &mut rng, progress)?);
        profiles.extend(profile_backbone(&case, options, &mut rng, progress)?);
        if weights.config.backbone.kind == crate::config::BackboneKind::Alike {
            profiles.extend(profile_descriptors(&case, options, &mut rng, progress)?);
        }
        profiles.extend(profile_full(&case, options, &mut rng, progress)?);
        return Ok(profiles);
    }
    for preset in &options.presets {
        let weights = Weights::init(&ModelConfig::preset(preset)?, 0)?;
        let case = Case::profiled(&weights, preset, options.iterations);
        profiles.extend(profile_matcher(&case, options, &mut rng, progress)?);
        profiles.extend(profile_backbone(&case, options, &mut rng, progress)?);
        profiles.extend(profile_full(&case, options, &mut rng, progress)?);
    }
    for name in &options.alike {
        let weights = alike_weights(name)?;
        let preset = format!("alike-{name}");
        let case = Case::profiled(&weights, &preset, 1);
        profiles.extend(profile_backbone(&case, options, &mut rng, progress)?);
        profiles.extend(profile_descriptors(&case, options, &mut rng, progress)?);
    }
    Ok(profiles)
}

/// Profiles of the multi-arm matcher graph of `case` at each keypoint count.
fn profile_matcher(
    case: &Case,
    options: &BenchOptions,
    rng: &mut ChaCha8Rng,
    progress: &dyn Fn(&str),
) -> Result<Vec<Profile>> {
    let model = case.model(GraphKind::Matcher, options.threads)?.into_matcher()?;
    let dim = case.weights.config.descriptor_dim;
    let mut profiles = Vec::new();
    for &k in &options.keypoints {
        progress(&format!("profile {} {k}", case.preset));
        let kp = [keypoints(k, (640, 480), rng), keypoints(k, (640, 480), rng)];
        let desc: Vec<f32> = (0..k * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let times = warm_profile(|| model.profile_descriptors([&kp[0], &kp[1]], [&desc, &desc], [(640.0, 480.0); 2]))?;
        profiles.push(Profile::new(format!("matcher, {k} kp"), case.preset, &times));
    }
    Ok(profiles)
}

/// Profiles of what `man match` runs of an ALIKE γ, the head only at the keypoints' taps, at
/// each image size.
fn profile_descriptors(
    case: &Case,
    options: &BenchOptions,
    rng: &mut ChaCha8Rng,
    progress: &dyn Fn(&str),
) -> Result<Vec<Profile>> {
    let describer = case.model(GraphKind::Descriptors, options.threads)?.into_descriptors()?;
    let draw = |(w, h), rng: &mut ChaCha8Rng| keypoints(PROFILED_KEYPOINTS, (w, h), rng);
    let profile = |image: &Image, kp: &Vec<[f32; 2]>| describer.profile_at(image, kp);
    per_image_size(case, options, rng, progress, ("descriptors", true), draw, profile)
}

/// Keypoints of the profiled ALIKE descriptors graphs and full graphs: `man match`'s default.
const PROFILED_KEYPOINTS: usize = 1024;

/// Profiles of the full graph of `case` (the one ONNX graph, as exported) at each image size.
fn profile_full(
    case: &Case,
    options: &BenchOptions,
    rng: &mut ChaCha8Rng,
    progress: &dyn Fn(&str),
) -> Result<Vec<Profile>> {
    let full = case.model(GraphKind::Full, options.threads)?.into_full()?;
    let k = PROFILED_KEYPOINTS;
    let draw = |(w, h), rng: &mut ChaCha8Rng| [keypoints(k, (w, h), rng), keypoints(k, (w, h), rng)];
    let profile = |image: &Image, kp: &[Vec<[f32; 2]>; 2]| full.profile_images([image, image], [&kp[0], &kp[1]]);
    per_image_size(case, options, rng, progress, ("full graph", true), draw, profile)
}

/// Profiles of the backbone graph of `case` at each image size.
fn profile_backbone(
    case: &Case,
    options: &BenchOptions,
    rng: &mut ChaCha8Rng,
    progress: &dyn Fn(&str),
) -> Result<Vec<Profile>> {
    let backbone = case.model(GraphKind::Backbone, options.threads)?.into_backbone()?;
    let profile = |image: &Image, _: &()| backbone.profile_dense(image);
    per_image_size(case, options, rng, progress, ("backbone", false), |_, _| (), profile)
}

/// A graph's profile at each image size of `options`: a random image of the size, and what
/// `draw` draws for it (keypoints), profiled by `profile`; labelled by the graph's name (and
/// `PROFILED_KEYPOINTS` where it takes keypoints).
fn per_image_size<K>(
    case: &Case,
    options: &BenchOptions,
    rng: &mut ChaCha8Rng,
    progress: &dyn Fn(&str),
    (graph, with_keypoints): (&str, bool),
    mut draw: impl FnMut((usize, usize), &mut ChaCha8Rng) -> K,
    mut profile: impl FnMut(&Image, &K) -> Result<Vec<NodeTime>>,
) -> Result<Vec<Profile>> {
    let mut profiles = Vec::new();
    for &(w, h) in &options.images {
        progress(&format!("profile {} {graph} {w}x{h}", case.preset));
        let image = random_image((w, h), rng)?;
        let kp = draw((w, h), rng);
        let times = warm_profile(|| profile(&image, &kp))?;
        let label = match with_keypoints {
            true => format!("{graph}, {w}x{h}, {PROFILED_KEYPOINTS} kp"),
            false => format!("{graph}, {w}x{h}"),
        };
        profiles.push(Profile::new(label, case.preset, &times));
    }
    Ok(profiles)
}

/// The profile of `run`'s second call: the first builds the plan for its shape.
fn warm_profile(mut run: impl FnMut() -> Result<Vec<NodeTime>>) -> Result<Vec<NodeTime>> {
    run()?;
    run()
}

/// A grey image of uniform noise.
fn random_image((w, h): (usize, usize), rng: &mut ChaCha8Rng) -> Result<Image> {
    Image::new(w, h, (0..w * h).map(|_| rng.random_range(0.0..1.0)).collect())
}

impl Profile {
    fn new(case: String, preset: &str, times: &[NodeTime]) -> Self {
        Self {
            case,
            preset: preset.to_string(),
            total_ms: times.iter().map(|t| t.ms).sum(),
            by_component: summed(times, |t| component(&t.node)),
            by_op: summed(times, |t| t.op.clone()),
            slowest: slowest(times, 20),
        }
    }
}

/// The spec component of a node: its top-level scope without a layer index (`gnn.3/…` → `gnn`).
fn component(node: &str) -> String {
    match node.split_once('/') {
        Some((scope, _)) => scope.trim_end_matches(|c: char| c.is_ascii_digit()).trim_end_matches('.').to_string(),
        None => "(top level)".into(),
    }
}

/// Node times summed by a key, largest first.
fn summed(times: &[NodeTime], key: impl Fn(&NodeTime) -> String) -> Vec<(String, f64)> {
    let mut sums = std::collections::BTreeMap::<String, f64>::new();
    for t in times {
        *sums.entry(key(t)).or_default() += t.ms;
    }
    let mut sums: Vec<_> = sums.into_iter().collect();
    sums.sort_by(|a, b| b.1.total_cmp(&a.1));
    sums
}

fn slowest(times: &[NodeTime], count: usize) -> Vec<(String, String, f64)> {
    let mut sorted: Vec<_> = times.iter().map(|t| (t.node.clone(), t.op.clone(), t.ms)).collect();
    sorted.sort_by(|a, b| b.2.total_cmp(&a.2));
    sorted.truncate(count);
    sorted
}

/// Profiles as text: the components, the ten costliest operators, the slowest nodes.
pub fn profile_table(profiles: &[Profile]) -> String {
    let mut s = String::new();
    for p in profiles {
        s.push_str(&format!("tract, {} multi-arm, {}: {:.1} ms in nodes\n", p.preset, p.case, p.total_ms));
        for (title, rows) in [("component", &p.by_component), ("operator", &p.by_op)] {
            s.push_str(&format!("  by {title}\n"));
            for (name, ms) in rows.iter().take(10) {
                s.push_str(&format!("    {name:<40} {ms:>10.1} ms {:>6.1}%\n", 100.0 * ms / p.total_ms));
            }
        }
        s.push_str("  slowest nodes\n");
        for (node, op, ms) in &p.slowest {
            s.push_str(&format!("    {node:<60} {op:<20} {ms:>8.1} ms\n"));
        }
    }
    s
}

/// The report as a table.
pub fn table(report: &BenchReport) -> String {
    let mut s = format!(
        "threads {}, our kernels' SIMD {}, faer sgemm 1024³: {:.1} GFLOP/s (rt tract+faer: tract with our faer kernels; ort-ext: onnxruntime at EXTENDED, not ALL)\n\n{:<8} {:<22} {:<6} {:<11} {:>5} {:<10} {:>6} {:>10} {:>10} {:>10} {:>10} {:>10} {:>8} {:>8}\n",
        report.threads,
        report.simd,
        report.sgemm_gflops_per_s,
        "graph",
        "preset",
        "arms",
        "sinkhorn",
        "T",
        "rt",
        "K",
        "image",
        "first ms",
        "median ms",
        "min ms",
        "max ms",
        "GFLOP",
        "GFLOP/s"
    );
    for r in &report.rows {
        let image = r.image.map(|[w, h]| format!("{w}x{h}")).unwrap_or_else(|| "-".into());
        s.push_str(&format!(
            "{:<8} {:<22} {:<6} {:<11} {:>5} {:<10} {:>6} {:>10} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>8.2} {:>8.1}\n",
            r.graph,
            r.preset,
            r.arms,
            r.sinkhorn,
            r.iterations,
            runtime_label(r.runtime, r.kernels, r.ort_extended),
            r.keypoints,
            image,
            r.time.first_ms,
            r.time.median_ms,
            r.time.min_ms,
            r.time.max_ms,
            r.gflop,
            r.gflops_per_s
        ));
    }
    for note in &report.notes {
        s.push_str(&format!("\nnote: {note}\n"));
    }
    s.push_str(&ratio_table(&report.ratios));
    s
}

/// Ratios as text: of the medians, and of the fastest runs.
fn ratio_table(ratios: &[Ratio]) -> String {
    let mut s = format!("\nratios {:>70} {:>8}\n", "median", "fastest");
    for r in ratios {
        s.push_str(&format!("  {:<75} {:>7.3} {:>8.3}\n", r.name, r.value, r.fastest));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::component;

    #[test]
    fn nodes_belong_to_their_top_level_scope() {
        assert_eq!(component("gnn.13/image0/MatMul_1099.pack_a"), "gnn");
        assert_eq!(component("sinkhorn/block2/Add_1619"), "sinkhorn");
        assert_eq!(component("arm.own/Gemm_3"), "arm.own");
        assert_eq!(component("keypoints0"), "(top level)");
    }
}
