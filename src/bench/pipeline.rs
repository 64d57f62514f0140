//! `man bench --pipeline`: the main job as `man match` runs it, stage by stage (decode,
//! detect, backbone ×2, matcher, the full graph, end to end), per runtime side by side, with
//! the plan building a fresh process pays shown apart from the runs.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::rounds::{in_rounds, Budget, Timed};
use super::{time, Timing};
use crate::error::{Error, Result};
use crate::graph::GraphKind;
use crate::image::Image;
use crate::pipeline::{match_files, prepare_image, KeypointSource, LoadOptions, ModelSource};
use crate::runtime::{
    BackboneGraph, DescriptorGraph, FullGraph, MatcherGraph, OrtOptimisation, PairGraphs, RuntimeKind, RuntimeOptions,
};
use crate::train::holdout::write_png;
use crate::train::scene::{ScenePair, SceneParams, TexturePool};
use crate::vision::detect::Detector;

#[derive(Clone, Debug)]
pub struct PipelineOptions {
    /// The model directory; the embedded default when `None`.
    pub model: Option<PathBuf>,
    /// Generated pairs of these sizes, unless `pair` is given.
    pub images: Vec<(usize, usize)>,
    /// A real pair to time instead of generated ones.
    pub pair: Option<[PathBuf; 2]>,
    pub keypoints: usize,
    pub detector: Detector,
    pub repeats: usize,
    pub threads: usize,
    pub runtimes: Vec<RuntimeKind>,
    /// Bytes of memory the runtimes' engines may hold at once; `None`: what this process holds
    /// and the machine has available when the bench starts.
    pub memory: Option<u64>,
}

/// A runtime as the pipeline is timed on it: tract with or without our faer kernels,
/// onnxruntime at ALL or EXTENDED.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Flavour {
    runtime: RuntimeKind,
    kernels: bool,
    ort: OrtOptimisation,
}

impl Flavour {
    /// The model of `source` in this flavour's runtime.
    fn options<'a>(&self, source: ModelSource<'a>, threads: usize) -> LoadOptions<'a> {
        let runtime =
            RuntimeOptions::new(self.runtime, threads).with_tract_kernels(self.kernels).with_ort_optimisation(self.ort);
        LoadOptions::new(source, runtime)
    }
}

impl std::fmt::Display for Flavour {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(&super::runtime_label(self.runtime, self.kernels, self.ort == OrtOptimisation::Extended))
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StageRow {
    /// (W, H) of the pair as the model sees it.
    pub image: [usize; 2],
    /// `tract`, `tract+faer`, `ort` or `ort-ext`; `-` for stages outside the runtime.
    pub runtime: String,
    pub stage: &'static str,
    pub time: Timing,
}

#[derive(Clone, Debug, Serialize)]
pub struct PipelineReport {
    pub threads: usize,
    /// As `BenchReport::simd`.
    pub simd: String,
    pub keypoints: usize,
    pub rows: Vec<StageRow>,
    pub ratios: Vec<super::Ratio>,
    /// How the runtimes were timed where not all side by side.
    pub notes: Vec<String>,
}

/// The stages of one runtime (their names, as the table and the ratios give them).
const PLAN: &str = "plan: load the model (fresh process)";
const FIRST_RUN: &str = "plan: optimise for this size (first run)";
const BACKBONE: &str = "backbone x2 (dense maps)";
const DESCRIBE: &str = "descriptors x2 (γ at the keypoints)";
const MATCHER: &str = "matcher";
const MATCH_STAGE: &str = "man match's match stage";
const FULL: &str = "full graph (one ONNX graph, as exported)";
const END_TO_END: &str = "end to end (decode, detect, match stage, report)";

pub fn run(options: &PipelineOptions, progress: &dyn Fn(&str)) -> Result<PipelineReport> {
    options.runtimes.iter().try_for_each(|&r| crate::runtime::check_available(r))?;
    let dir = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    let pairs = match &options.pair {
        Some(pair) => vec![pair.clone()],
        None => options.images.iter().map(|&size| generated_pair(dir.path(), size)).collect::<Result<_>>()?,
    };
    let source = match &options.model {
        Some(dir) => ModelSource::Dir(dir),
        None => ModelSource::Default,
    };
    let flavours: Vec<Flavour> = options
        .runtimes
        .iter()
        .flat_map(|&runtime| super::variants(runtime).map(|(kernels, ort)| Flavour { runtime, kernels, ort }))
        .collect();
    let in_tract = LoadOptions::new(source, RuntimeOptions::tract(options.threads));
    let keypoints =
        KeypointSource::Detector { detector: options.detector, max_keypoints: options.keypoints }.resolve(&in_tract)?;
    // What the runtime-free stages need of the model: its input channels and limits (from the
    // descriptors graph, the cheapest to load).
    let reference = in_tract.graph(GraphKind::Descriptors)?;
    let (channels, limits) = (reference.layout.backbone.input_channels(), &reference.limits);
    let memory = Budget::new(options.memory);
    let (mut rows, mut notes) = (Vec::new(), Vec::new());
    for paths in &pairs {
        let paths = [paths[0].as_path(), paths[1].as_path()];
        progress(&format!("pipeline {} {}", paths[0].display(), paths[1].display()));
        // The runtime-free stages, once: what every runtime's end-to-end time also holds.
        let prepared = [0, 1].map(|i| prepare_image(paths[i], None, channels, &keypoints, None, limits));
        let [a, b] = prepared;
        let prepared = [a?, b?];
        let size = [prepared[0].resized.image.width, prepared[0].resized.image.height];
        let outside = |stage, time| StageRow { image: size, runtime: "-".into(), stage, time };
        rows.push(outside(
            "decode + check",
            time(options.repeats, || {
                paths.iter().try_for_each(|p| crate::vision::load::load_image(p, channels).map(|_| ()))
            })?,
        ));
        rows.push(outside(
            "detect x2",
            time(options.repeats, || prepared.iter().try_for_each(|p| keypoints.detect(&p.resized.image).map(|_| ())))?,
        ));
        let images = [&prepared[0].resized.image, &prepared[1].resized.image];
        let kp = [prepared[0].model_keypoints.as_slice(), prepared[1].model_keypoints.as_slice()];
        let sizes = [0, 1].map(|i| (images[i].width as f32, images[i].height as f32));
        let inputs = (paths, images, kp, sizes);
        let rounds = in_rounds(
            &flavours,
            STAGES.len(),
            options.repeats,
            memory,
            |&flavour| Loaded::new(source, flavour, options.threads, images, kp),
            |graphs, stage| graphs.run(stage, inputs, &keypoints, source, options.threads),
            (&format!("pipeline {}x{}", size[0], size[1]), progress),
        )?;
        notes.extend(rounds.note(&format!("{}x{}: runtimes", size[0], size[1])));
        for Timed { case: flavour, samples } in &rounds.timed {
            let row = |stage, time| StageRow { image: size, runtime: flavour.to_string(), stage, time };
            let timings: Vec<Timing> = samples.iter().map(|s| Timing::of_samples(s)).collect();
            for (stage, &name) in STAGES.iter().enumerate() {
                if name == MATCH_STAGE {
                    // What the first run costs beyond the others; onnxruntime's first run can
                    // come out faster than their median (it prepares nothing per size), and a
                    // negative cost would only be noise.
                    let first = (timings[stage].first_ms - timings[stage].median_ms).max(0.0);
                    rows.push(row(
                        FIRST_RUN,
                        Timing { first_ms: first, median_ms: first, min_ms: first, max_ms: first },
                    ));
                }
                rows.push(row(name, timings[stage]));
            }
        }
    }
    let ratios = super::Ratio::of_both(|stat| ratios(&rows, stat));
    Ok(PipelineReport {
        threads: options.threads,
        simd: super::simd_level(),
        keypoints: options.keypoints,
        rows,
        ratios,
        notes,
    })
}

/// The stages timed in rounds, in the order of the table (the first run of the match stage
/// follows from its own samples).
const STAGES: [&str; 7] = [PLAN, MATCH_STAGE, BACKBONE, DESCRIBE, MATCHER, FULL, END_TO_END];

/// One pair's images and keypoints, as the stages take them.
type Inputs<'a> = ([&'a Path; 2], [&'a Image; 2], [&'a [[f32; 2]]; 2], [(f32, f32); 2]);

/// One runtime's graphs, loaded once for every round.
struct Loaded {
    flavour: Flavour,
    pair: PairGraphs,
    backbone: BackboneGraph,
    describer: DescriptorGraph,
    matcher: MatcherGraph,
    full: FullGraph,
    descriptors: [Vec<f32>; 2],
}

impl Loaded {
    fn new(
        source: ModelSource,
        flavour: Flavour,
        threads: usize,
        images: [&Image; 2],
        kp: [&[[f32; 2]]; 2],
    ) -> Result<Self> {
        let load = |graph| flavour.options(source, threads).graph(graph);
        let describer = load(GraphKind::Descriptors)?.into_descriptors()?;
        let [d0, d1] = [0, 1].map(|i| describer.describe(images[i], kp[i]));
        Ok(Self {
            flavour,
            pair: Self::load_pair(source, flavour, threads)?,
            backbone: load(GraphKind::Backbone)?.into_backbone()?,
            matcher: load(GraphKind::Matcher)?.into_matcher()?,
            full: load(GraphKind::Full)?.into_full()?,
            descriptors: [d0?, d1?],
            describer,
        })
    }

    /// What a `man match` process loads and plans: the descriptors and matcher graphs.
    fn load_pair(source: ModelSource, flavour: Flavour, threads: usize) -> Result<PairGraphs> {
        flavour.options(source, threads).pair_graphs()
    }

    /// Runs STAGES[stage] once.
    fn run(
        &self,
        stage: usize,
        (paths, images, kp, sizes): Inputs,
        keypoints: &KeypointSource,
        source: ModelSource,
        threads: usize,
    ) -> Result<()> {
        match STAGES[stage] {
            PLAN => Self::load_pair(source, self.flavour, threads).map(|_| ()),
            MATCH_STAGE => self.pair.match_images(images, kp).map(|_| ()),
            BACKBONE => images.iter().try_for_each(|i| self.backbone.dense(i).map(|_| ())),
            DESCRIBE => (0..2).try_for_each(|i| self.describer.describe(images[i], kp[i]).map(|_| ())),
            MATCHER => {
                let [d0, d1] = &self.descriptors;
                self.matcher.match_descriptors(kp, [d0, d1], sizes).map(|_| ())
            }
            FULL => self.full.match_images(images, kp).map(|_| ()),
            END_TO_END => match_files(&self.pair, paths, keypoints, None, false).map(|_| ()),
            other => unreachable!("{other} is not one of STAGES"),
        }
    }
}

/// A generated pair of this size (a 3D scene, two views) written as PNGs under `dir`.
fn generated_pair(dir: &Path, (width, height): (usize, usize)) -> Result<[PathBuf; 2]> {
    let scene = ScenePair::generate(&SceneParams { width, height }, &TexturePool::new(Vec::new(), 4, 0), 7);
    let paths = [0, 1].map(|v| dir.join(format!("{width}x{height}_{v}.png")));
    for (view, path) in scene.views.iter().zip(&paths) {
        write_png(view, path)?;
    }
    Ok(paths)
}

/// Each runtime's stage time against onnxruntime's, and the kernels on against off, of the
/// times as `stat` takes them from a timing.
fn ratios(rows: &[StageRow], stat: fn(&Timing) -> f64) -> Vec<(String, f64)> {
    let find = |image: [usize; 2], runtime: &str, stage: &str| {
        rows.iter().find(|r| r.image == image && r.runtime == runtime && r.stage == stage).map(|r| stat(&r.time))
    };
    let mut images: Vec<[usize; 2]> = rows.iter().map(|r| r.image).collect();
    images.dedup();
    let mut out = Vec::new();
    for [w, h] in images {
        for stage in [PLAN, FIRST_RUN, BACKBONE, DESCRIBE, MATCHER, MATCH_STAGE, FULL, END_TO_END] {
            for (a, b) in [("tract", "ort"), ("tract+faer", "ort"), ("tract+faer", "tract"), ("ort-ext", "ort")] {
                // (No ratio to a first run that cost nothing extra.)
                if let Some((x, y)) = find([w, h], a, stage).zip(find([w, h], b, stage)).filter(|&(_, y)| y > 0.0) {
                    out.push((format!("{w}x{h} {stage}: {a}/{b}"), x / y));
                }
            }
        }
    }
    out
}

/// The report as a table.
pub fn table(report: &PipelineReport) -> String {
    let mut s = format!(
        "the main job, {} keypoints per image, {} threads, our kernels' SIMD {}\n\n{:<10} {:<11} {:<48} {:>10} {:>10} {:>10} {:>10}\n",
        report.keypoints, report.threads, report.simd, "image", "rt", "stage", "first ms", "median ms", "min ms", "max ms"
    );
    for r in &report.rows {
        s.push_str(&format!(
            "{:<10} {:<11} {:<48} {:>10.1} {:>10.1} {:>10.1} {:>10.1}\n",
            format!("{}x{}", r.image[0], r.image[1]),
            r.runtime,
            r.stage,
            r.time.first_ms,
            r.time.median_ms,
            r.time.min_ms,
            r.time.max_ms
        ));
    }
    for note in &report.notes {
        s.push_str(&format!("\nnote: {note}\n"));
    }
    s.push_str(&super::ratio_table(&report.ratios));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With no memory to spare, each runtime is loaded, timed and dropped before the next: all
    /// stages still timed for each, every round, and the report says so.
    #[test]
    fn runtimes_too_large_together_are_timed_one_after_another() {
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("model/man-tiny-generated");
        let options = PipelineOptions {
            model: Some(model),
            images: vec![(96, 64)],
            pair: None,
            keypoints: 40,
            detector: Detector::Harris,
            repeats: 2,
            threads: 2,
            runtimes: vec![RuntimeKind::Tract],
            memory: Some(0),
        };
        let report = run(&options, &|_| {}).unwrap();
        for runtime in ["tract", "tract+faer"] {
            for stage in STAGES {
                let row = report.rows.iter().find(|r| r.runtime == runtime && r.stage == stage).unwrap();
                assert!(row.time.median_ms > 0.0 && row.time.min_ms <= row.time.max_ms, "{runtime} {stage}");
            }
        }
        assert_eq!(report.notes.len(), 1, "{:?}", report.notes);
        assert!(report.notes[0].ends_with("tract | tract+faer"), "{}", report.notes[0]);
    }
}
