//! `man bench --pipeline`: the main job as `man match` runs it, stage by stage (decode,
//! detect, backbone ×2, matcher, the full graph, end to end), per runtime side by side, with
//! the plan building a fresh process pays shown apart from the runs.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{time, Timing};
use crate::error::{Error, Result};
use crate::graph::GraphKind;
use crate::pipeline::{
    load_model, load_model_at, load_pair_graphs_at, match_files, prepare_image, KeypointSource, ModelSource,
};
use crate::runtime::{OrtOptimisation, PairGraphs, RuntimeKind};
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
}

/// A runtime as the pipeline is timed on it: tract with or without our faer kernels,
/// onnxruntime at ALL or EXTENDED.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Flavour {
    runtime: RuntimeKind,
    kernels: bool,
    ort: OrtOptimisation,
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
    pub keypoints: usize,
    pub rows: Vec<StageRow>,
    pub ratios: Vec<super::Ratio>,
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
    let keypoints = KeypointSource::Detector { detector: options.detector, max_keypoints: options.keypoints }.resolve(
        &source,
        RuntimeKind::Tract,
        options.threads,
    )?;
    // What the runtime-free stages need of the model: its input channels and limits (from the
    // descriptors graph, the cheapest to load).
    let reference = load_model(source, GraphKind::Descriptors, RuntimeKind::Tract, options.threads, None)?;
    let (channels, limits) = (reference.layout.backbone.input_channels(), &reference.limits);
    let mut rows = Vec::new();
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
        for &flavour in &flavours {
            progress(&format!("pipeline {}x{} {flavour}", size[0], size[1]));
            let row = |stage, time| StageRow { image: size, runtime: flavour.to_string(), stage, time };
            let load = |graph| -> Result<crate::runtime::Model> {
                let model = load_model_at(source, graph, flavour.runtime, options.threads, None, flavour.ort)?;
                Ok(model.with_tract_kernels(flavour.kernels))
            };
            // What a `man match` process loads and plans: the descriptors and matcher graphs.
            let load_pair = || -> Result<PairGraphs> {
                let pair = load_pair_graphs_at(source, flavour.runtime, options.threads, None, flavour.ort)?;
                Ok(pair.with_tract_kernels(flavour.kernels))
            };
            rows.push(row(PLAN, time(options.repeats, || load_pair().map(|_| ()))?));
            let pair = load_pair()?;
            let stage_time = time(options.repeats, || pair.match_images(images, kp).map(|_| ()))?;
            let first = stage_time.first_ms - stage_time.median_ms;
            rows.push(row(FIRST_RUN, Timing { first_ms: first, median_ms: first, min_ms: first, max_ms: first }));
            let backbone = load(GraphKind::Backbone)?.into_backbone()?;
            rows.push(row(
                BACKBONE,
                time(options.repeats, || images.iter().try_for_each(|i| backbone.dense(i).map(|_| ())))?,
            ));
            let describer = load(GraphKind::Descriptors)?.into_descriptors()?;
            rows.push(row(
                DESCRIBE,
                time(options.repeats, || (0..2).try_for_each(|i| describer.describe(images[i], kp[i]).map(|_| ())))?,
            ));
            let [d0, d1] = [0, 1].map(|i| describer.describe(images[i], kp[i]));
            let (d0, d1) = (d0?, d1?);
            let matcher = load(GraphKind::Matcher)?.into_matcher()?;
            let sizes = [0, 1].map(|i| (images[i].width as f32, images[i].height as f32));
            rows.push(row(
                MATCHER,
                time(options.repeats, || matcher.match_descriptors(kp, [&d0, &d1], sizes).map(|_| ()))?,
            ));
            rows.push(row(MATCH_STAGE, stage_time));
            let full = load(GraphKind::Full)?.into_full()?;
            rows.push(row(FULL, time(options.repeats, || full.match_images(images, kp).map(|_| ()))?));
            rows.push(row(
                END_TO_END,
                time(options.repeats, || match_files(&pair, paths, &keypoints, None).map(|_| ()))?,
            ));
        }
    }
    let ratios = ratios(&rows);
    Ok(PipelineReport { threads: options.threads, keypoints: options.keypoints, rows, ratios })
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

/// Each runtime's stage time against onnxruntime's, and the kernels on against off.
fn ratios(rows: &[StageRow]) -> Vec<super::Ratio> {
    let find = |image: [usize; 2], runtime: &str, stage: &str| {
        rows.iter().find(|r| r.image == image && r.runtime == runtime && r.stage == stage).map(|r| r.time.median_ms)
    };
    let mut images: Vec<[usize; 2]> = rows.iter().map(|r| r.image).collect();
    images.dedup();
    let mut out = Vec::new();
    for [w, h] in images {
        for stage in [PLAN, FIRST_RUN, BACKBONE, DESCRIBE, MATCHER, MATCH_STAGE, FULL, END_TO_END] {
            for (a, b) in [("tract", "ort"), ("tract+faer", "ort"), ("tract+faer", "tract"), ("ort-ext", "ort")] {
                if let Some((x, y)) = find([w, h], a, stage).zip(find([w, h], b, stage)) {
                    out.push(super::Ratio { name: format!("{w}x{h} {stage}: {a}/{b}"), value: x / y });
                }
            }
        }
    }
    out
}

/// The report as a table.
pub fn table(report: &PipelineReport) -> String {
    let mut s = format!(
        "the main job, {} keypoints per image, {} threads\n\n{:<10} {:<11} {:<48} {:>10} {:>10} {:>10} {:>10}\n",
        report.keypoints, report.threads, "image", "rt", "stage", "first ms", "median ms", "min ms", "max ms"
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
    s.push_str("\nratios\n");
    for r in &report.ratios {
        s.push_str(&format!("  {:<75} {:>7.3}\n", r.name, r.value));
    }
    s
}
