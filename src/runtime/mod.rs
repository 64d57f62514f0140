//! Runtimes for the exported graphs: tract (pure Rust, the default) and onnxruntime (feature
//! `ort`, the cross-check). An `Engine` only runs a graph; `Model` holds what is common:
//! reading the graph's self-description, checking inputs, answering empty inputs, and turning
//! outputs into matches.

pub mod kernels;
#[cfg(feature = "ort")]
pub mod ort;
pub mod tract;

use std::collections::BTreeMap;

use prost::Message;
use tract_onnx::pb;

use crate::choice::{named_choices, Choice};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::graph::man::GRAPH_KEY;
use crate::graph::GraphKind;
use crate::image::{validate_keypoints, Image};
use crate::layout::{io, Layout};
use crate::limits::Limits;
use crate::matches::Matches;
use crate::weights::CONFIG_KEY;

/// A graph input (every MAN graph input is f32).
pub struct Input {
    pub name: &'static str,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A graph output.
pub enum Output {
    F32(Vec<usize>, Vec<f32>),
    I64(Vec<usize>, Vec<i64>),
}

/// Time one node of a graph took in one run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NodeTime {
    /// The runtime's name for the node's operator.
    pub op: String,
    /// The node's name, which starts with the spec component's scope (e.g. `gnn.3/image0/…`).
    pub node: String,
    pub ms: f64,
}

/// The engine a graph is loaded into. Both run graphs on named inputs; per-node profiles
/// are a tract extension.
enum Backend {
    Tract(Box<tract::TractEngine>),
    #[cfg(feature = "ort")]
    Ort(ort::OrtEngine),
}

impl Backend {
    fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>> {
        match self {
            Backend::Tract(engine) => engine.run(inputs),
            #[cfg(feature = "ort")]
            Backend::Ort(engine) => engine.run(inputs),
        }
    }

    fn profile(&self, inputs: Vec<Input>) -> Result<Vec<NodeTime>> {
        match self {
            Backend::Tract(engine) => engine.profile(inputs),
            #[cfg(feature = "ort")]
            Backend::Ort(_) => Err(Error::runtime("onnxruntime", "per-node profiles are a tract feature")),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RuntimeKind {
    /// tract, pure Rust.
    Tract,
    /// onnxruntime, loaded from its shared library (build with `--features ort`).
    Ort,
}

named_choices!(RuntimeKind, "runtime", { Tract => "tract", Ort => "ort" });

/// onnxruntime's graph optimisation level. Every graph runs at `All`; `man bench` also runs
/// `Extended` (no layout transforms) to show how much of onnxruntime's lead those are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OrtOptimisation {
    Extended,
    All,
}

/// How a graph runs: the runtime, its threads, onnxruntime's optimisation level, whether tract
/// uses our kernels, and the limits every run is checked against.
#[derive(Clone, Copy, Debug)]
pub struct RuntimeOptions {
    pub runtime: RuntimeKind,
    /// Threads of the runtime's pool (1: the caller's thread).
    pub threads: usize,
    /// onnxruntime's graph optimisation level (tract ignores it).
    pub ort_optimisation: OrtOptimisation,
    /// tract's plans with our kernels (`kernels`); onnxruntime ignores it.
    pub tract_kernels: bool,
    /// What one run may take.
    pub limits: Limits,
}

impl RuntimeOptions {
    /// `runtime` on `threads` threads, onnxruntime fully optimised, tract with our kernels
    /// (unless `MAN_TRACT_KERNELS=off`), the default limits.
    pub fn new(runtime: RuntimeKind, threads: usize) -> Self {
        Self {
            runtime,
            threads,
            ort_optimisation: OrtOptimisation::All,
            tract_kernels: kernels::enabled(),
            limits: Limits::default(),
        }
    }

    /// tract on `threads` threads.
    pub fn tract(threads: usize) -> Self {
        Self::new(RuntimeKind::Tract, threads)
    }

    pub fn with_threads(self, threads: usize) -> Self {
        Self { threads, ..self }
    }

    pub fn with_tract_kernels(self, tract_kernels: bool) -> Self {
        Self { tract_kernels, ..self }
    }

    pub fn with_ort_optimisation(self, ort_optimisation: OrtOptimisation) -> Self {
        Self { ort_optimisation, ..self }
    }

    pub fn with_limits(self, limits: Limits) -> Self {
        Self { limits, ..self }
    }
}

/// What a graph run returns beyond the matches, when the graph was exported with it.
#[derive(Clone, Debug, Default)]
pub struct GraphOutputs {
    pub matches: Matches,
    /// [1, arms, M+1, N+1] and its values, with `--with-log-assignment`.
    pub log_assignment: Option<(Vec<usize>, Vec<f32>)>,
    /// Auxiliary head probabilities by output name, with `--with-aux`.
    pub aux: BTreeMap<String, Vec<f32>>,
}

/// What a backbone graph gives for one image.
#[derive(Clone, Debug)]
pub struct DenseMaps {
    /// [1, D, h, w].
    pub shape: Vec<usize>,
    pub dense: Vec<f32>,
    /// The keypoint score map [1, 1, H, W] of backbones that have one (`alike`).
    pub score: Option<Vec<f32>>,
}

/// An exported MAN graph of any kind, loaded into a runtime; `into_full`, `into_matcher`
/// and `into_backbone` check its kind once and give the typed handle that runs it.
pub struct Model {
    pub kind: GraphKind,
    pub config: ModelConfig,
    pub layout: Layout,
    /// What one run may take; checked before every run.
    pub limits: Limits,
    output_names: Vec<String>,
    engine: Backend,
}

/// The full graph: images and keypoints in, matches out.
pub struct FullGraph(Model);
/// The matcher graph: keypoints and descriptors in, matches out.
pub struct MatcherGraph(Model);
/// The backbone graph: an image in, the dense map (and score map) out.
pub struct BackboneGraph(Model);
/// The descriptors graph: an image and keypoints in, γ's descriptors there out.
pub struct DescriptorGraph(Model);

macro_rules! typed_graph {
    ($handle:ident, $kind:expr, $into:ident) => {
        impl std::ops::Deref for $handle {
            type Target = Model;
            fn deref(&self) -> &Model {
                &self.0
            }
        }

        impl std::ops::DerefMut for $handle {
            fn deref_mut(&mut self) -> &mut Model {
                &mut self.0
            }
        }

        impl Model {
            pub fn $into(self) -> Result<$handle> {
                self.expect_kind($kind)?;
                Ok($handle(self))
            }
        }
    };
}

typed_graph!(FullGraph, GraphKind::Full, into_full);
typed_graph!(MatcherGraph, GraphKind::Matcher, into_matcher);
typed_graph!(BackboneGraph, GraphKind::Backbone, into_backbone);
typed_graph!(DescriptorGraph, GraphKind::Descriptors, into_descriptors);

/// Reads the self-description of a MAN graph: its kind, config and output names.
fn describe(proto: &pb::ModelProto, origin: &str) -> Result<(GraphKind, ModelConfig, Vec<String>)> {
    let meta = |key: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == key)
            .map(|p| p.value.clone())
            .ok_or_else(|| Error::graph(origin, format!("no `{key}` in the ONNX metadata: not a MAN graph")))
    };
    let kind: GraphKind = meta(GRAPH_KEY)?.parse().map_err(|e: Error| Error::graph(origin, e.to_string()))?;
    let config = ModelConfig::from_json(&meta(CONFIG_KEY)?)
        .map_err(|e| Error::graph(origin, format!("embedded config: {e}")))?;
    let graph = proto.graph.as_ref().ok_or_else(|| Error::graph(origin, "no graph"))?;
    // Every graph output must be some value of the graph (tract panics on one that is not).
    let values: std::collections::HashSet<&str> = graph
        .node
        .iter()
        .flat_map(|n| n.output.iter().map(String::as_str))
        .chain(graph.initializer.iter().map(|t| t.name.as_str()))
        .chain(graph.input.iter().map(|i| i.name.as_str()))
        .collect();
    if let Some(orphan) = graph.output.iter().find(|o| !values.contains(o.name.as_str())) {
        return Err(Error::graph(origin, format!("graph output `{}` is produced by no node", orphan.name)));
    }
    let outputs = graph.output.iter().map(|o| o.name.clone()).collect();
    Ok((kind, config, outputs))
}

impl Model {
    /// Loads ONNX bytes into a runtime; `origin` names the source in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str, options: &RuntimeOptions) -> Result<Self> {
        let proto =
            pb::ModelProto::decode(bytes).map_err(|e| Error::graph(origin, format!("not an ONNX file ({e})")))?;
        let (kind, config, output_names) = describe(&proto, origin)?;
        let engine = match options.runtime {
            RuntimeKind::Tract => {
                let engine = tract::TractEngine::new(&proto, origin, options.threads, options.tract_kernels)?;
                Backend::Tract(Box::new(engine))
            }
            RuntimeKind::Ort => ort_engine(bytes, origin, options.threads, options.ort_optimisation)?,
        };
        let layout = Layout::new(&config);
        Ok(Self { kind, config, layout, limits: options.limits, output_names, engine })
    }

    fn expect_kind(&self, kind: GraphKind) -> Result<()> {
        if self.kind != kind {
            return Err(Error::graph(
                "",
                format!("this is a {} graph; the call needs a {} graph", self.kind.name(), kind.name()),
            ));
        }
        Ok(())
    }

    fn check_run(&self, images: &[(usize, usize)], m: usize, n: usize) -> Result<()> {
        self.limits.check_run(&self.layout, self.config.descriptor_dim, self.config.heads, images, m, n)
    }
}

impl FullGraph {
    /// Images and keypoints → matches.
    pub fn match_images(&self, images: [&Image; 2], keypoints: [&[[f32; 2]]; 2]) -> Result<GraphOutputs> {
        match self.inputs(images, keypoints)? {
            Some(inputs) => self.collect(self.engine.run(inputs)?),
            None => Ok(self.empty_result(keypoints).expect("empty keypoints")),
        }
    }

    /// One run of `match_images`, timing every node (tract only).
    pub fn profile_images(&self, images: [&Image; 2], keypoints: [&[[f32; 2]]; 2]) -> Result<Vec<NodeTime>> {
        match self.inputs(images, keypoints)? {
            Some(inputs) => self.engine.profile(inputs),
            None => Ok(Vec::new()),
        }
    }

    /// The checked inputs, or None when a side has no keypoints (as the matcher graph's).
    fn inputs(&self, images: [&Image; 2], keypoints: [&[[f32; 2]]; 2]) -> Result<Option<Vec<Input>>> {
        for i in 0..2 {
            images[i].validate(io::IMAGES[i])?;
            self.limits.check_image(io::IMAGES[i], images[i].width, images[i].height)?;
            validate_keypoints(keypoints[i], io::KEYPOINTS[i])?;
        }
        let sizes = images.map(|im| (im.width, im.height));
        self.check_run(&sizes, keypoints[0].len(), keypoints[1].len())?;
        if keypoints[0].is_empty() || keypoints[1].is_empty() {
            return Ok(None);
        }
        Ok(Some(vec![
            self.image_input(io::IMAGES[0], images[0]),
            self.image_input(io::IMAGES[1], images[1]),
            keypoint_input(io::KEYPOINTS[0], keypoints[0]),
            keypoint_input(io::KEYPOINTS[1], keypoints[1]),
        ]))
    }
}

/// What `man match` runs on a pair: a full graph, or γ's descriptors graph on each image and
/// then the matcher graph, the same ops on the same values (what tract runs of a model it
/// builds the graphs of; `pipeline::load_pair_graphs` chooses). Two graphs because tract
/// types and declutters a graph with ALIKE's size-dependent padding anew for every image
/// size, and in the full graph the whole matcher with it (its unrolled Sinkhorn is most of the
/// nodes), where the matcher graph is typed once at load; and because the second image's
/// descriptors then run in the memory the first's freed, which a fresh process would
/// otherwise fault in twice.
#[allow(clippy::large_enum_variant)] // one per process: its size does not matter
pub enum PairGraphs {
    Full(FullGraph),
    Staged { describer: DescriptorGraph, matcher: MatcherGraph },
}

impl PairGraphs {
    /// The model it runs (the matcher's, for two graphs).
    pub fn model(&self) -> &Model {
        match self {
            Self::Full(full) => full,
            Self::Staged { matcher, .. } => matcher,
        }
    }

    /// Images and keypoints → matches, each input checked under its name in the full graph.
    pub fn match_images(&self, images: [&Image; 2], keypoints: [&[[f32; 2]]; 2]) -> Result<GraphOutputs> {
        match self {
            Self::Full(full) => full.match_images(images, keypoints),
            Self::Staged { describer, matcher } => {
                let describe =
                    |i: usize| describer.describe_as(images[i], keypoints[i], [io::IMAGES[i], io::KEYPOINTS[i]]);
                let (d0, d1) = (describe(0)?, describe(1)?);
                let sizes = images.map(|im| (im.width as f32, im.height as f32));
                matcher.match_descriptors(keypoints, [&d0, &d1], sizes)
            }
        }
    }
}

impl PairGraphs {
    /// Image 0 against each of `alternatives` of image 1 (an image and its keypoints), image 0
    /// described once where the graphs are two.
    pub fn match_alternatives(
        &self,
        image0: (&Image, &[[f32; 2]]),
        alternatives: &[(Image, Vec<[f32; 2]>)],
    ) -> Result<Vec<GraphOutputs>> {
        match self {
            Self::Full(_) => {
                alternatives.iter().map(|(image, kp)| self.match_images([image0.0, image], [image0.1, kp])).collect()
            }
            Self::Staged { describer, matcher } => {
                let d0 = describer.describe_as(image0.0, image0.1, [io::IMAGES[0], io::KEYPOINTS[0]])?;
                let size0 = (image0.0.width as f32, image0.0.height as f32);
                alternatives
                    .iter()
                    .map(|(image, kp)| {
                        let d1 = describer.describe_as(image, kp, [io::IMAGES[1], io::KEYPOINTS[1]])?;
                        let size1 = (image.width as f32, image.height as f32);
                        matcher.match_descriptors([image0.1, kp], [&d0, &d1], [size0, size1])
                    })
                    .collect()
            }
        }
    }
}

impl MatcherGraph {
    /// Keypoints, descriptors [K·D] row-major and image sizes (W, H) → matches.
    pub fn match_descriptors(
        &self,
        keypoints: [&[[f32; 2]]; 2],
        descriptors: [&[f32]; 2],
        image_sizes: [(f32, f32); 2],
    ) -> Result<GraphOutputs> {
        match self.descriptor_inputs(keypoints, descriptors, image_sizes)? {
            Some(inputs) => self.collect(self.engine.run(inputs)?),
            None => Ok(self.empty_result(keypoints).expect("empty keypoints")),
        }
    }

    /// As `match_descriptors`, timing every node (tract only).
    pub fn profile_descriptors(
        &self,
        keypoints: [&[[f32; 2]]; 2],
        descriptors: [&[f32]; 2],
        image_sizes: [(f32, f32); 2],
    ) -> Result<Vec<NodeTime>> {
        match self.descriptor_inputs(keypoints, descriptors, image_sizes)? {
            Some(inputs) => self.engine.profile(inputs),
            None => Ok(Vec::new()),
        }
    }

    /// The checked matcher-graph inputs, or None when a side has no keypoints.
    fn descriptor_inputs(
        &self,
        keypoints: [&[[f32; 2]]; 2],
        descriptors: [&[f32]; 2],
        image_sizes: [(f32, f32); 2],
    ) -> Result<Option<Vec<Input>>> {
        let d = self.config.descriptor_dim;
        for (i, (kp, desc)) in keypoints.iter().zip(descriptors).enumerate() {
            validate_keypoints(kp, io::KEYPOINTS[i])?;
            if desc.len() != kp.len() * d {
                return Err(Error::graph(
                    "",
                    format!("{}: {} values for {} keypoints of width {d}", io::DESCRIPTORS[i], desc.len(), kp.len()),
                ));
            }
        }
        if keypoints[0].is_empty() || keypoints[1].is_empty() {
            return Ok(None);
        }
        self.check_run(&[], keypoints[0].len(), keypoints[1].len())?;
        let desc =
            |name, i: usize| Input { name, shape: vec![1, keypoints[i].len(), d], data: descriptors[i].to_vec() };
        let size = |name, (w, h): (f32, f32)| Input { name, shape: vec![1, 2], data: vec![w, h] };
        let inputs = vec![
            keypoint_input(io::KEYPOINTS[0], keypoints[0]),
            keypoint_input(io::KEYPOINTS[1], keypoints[1]),
            desc(io::DESCRIPTORS[0], 0),
            desc(io::DESCRIPTORS[1], 1),
            size(io::IMAGE_SIZES[0], image_sizes[0]),
            size(io::IMAGE_SIZES[1], image_sizes[1]),
        ];
        Ok(Some(inputs))
    }
}

impl BackboneGraph {
    /// Image → dense map and, for backbones that have one, the score map.
    pub fn dense(&self, image: &Image) -> Result<DenseMaps> {
        image.validate(io::IMAGE)?;
        self.limits.check_image(io::IMAGE, image.width, image.height)?;
        self.check_run(&[(image.width, image.height)], 0, 0)?;
        let mut outputs = self.engine.run(vec![self.image_input(io::IMAGE, image)])?;
        let score = match outputs.remove(io::SCORE) {
            Some(Output::F32(_, values)) => Some(values),
            _ => None,
        };
        match outputs.remove(io::DENSE) {
            Some(Output::F32(shape, dense)) => Ok(DenseMaps { shape, dense, score }),
            _ => Err(Error::runtime("the backbone graph", format!("gave no f32 `{}` output", io::DENSE))),
        }
    }

    /// As `dense`, timing every node (tract only).
    pub fn profile_dense(&self, image: &Image) -> Result<Vec<NodeTime>> {
        image.validate(io::IMAGE)?;
        self.engine.profile(vec![self.image_input(io::IMAGE, image)])
    }
}

impl DescriptorGraph {
    /// γ's descriptors [K·D] row-major at the keypoints, sampled as design §2 says.
    pub fn describe(&self, image: &Image, keypoints: &[[f32; 2]]) -> Result<Vec<f32>> {
        self.describe_as(image, keypoints, [io::IMAGE, io::KEYPOINT_SET])
    }

    /// As `describe`, a bad input named as `names` ([image, keypoints]) say: what a graph
    /// that runs this one for its own inputs calls them.
    fn describe_as(&self, image: &Image, keypoints: &[[f32; 2]], names: [&str; 2]) -> Result<Vec<f32>> {
        let Some(inputs) = self.inputs(image, keypoints, names)? else { return Ok(Vec::new()) };
        match self.engine.run(inputs)?.remove(io::DESCRIPTOR_SET) {
            Some(Output::F32(_, values)) => Ok(values),
            _ => Err(Error::runtime("the descriptors graph", format!("gave no f32 `{}` output", io::DESCRIPTOR_SET))),
        }
    }

    /// Per-node times of one run of `describe` (tract only; empty without keypoints).
    pub fn profile_at(&self, image: &Image, keypoints: &[[f32; 2]]) -> Result<Vec<NodeTime>> {
        match self.inputs(image, keypoints, [io::IMAGE, io::KEYPOINT_SET])? {
            Some(inputs) => self.engine.profile(inputs),
            None => Ok(Vec::new()),
        }
    }

    /// The checked inputs, or None without keypoints; a bad one named as `names` say.
    fn inputs(&self, image: &Image, keypoints: &[[f32; 2]], names: [&str; 2]) -> Result<Option<Vec<Input>>> {
        image.validate(names[0])?;
        self.limits.check_image(names[0], image.width, image.height)?;
        validate_keypoints(keypoints, names[1])?;
        self.check_run(&[(image.width, image.height)], keypoints.len(), 0)?;
        if keypoints.is_empty() {
            return Ok(None);
        }
        Ok(Some(vec![self.image_input(io::IMAGE, image), keypoint_input(io::KEYPOINT_SET, keypoints)]))
    }
}

impl Model {
    /// An image input [1, C, H, W] in the backbone's channels.
    fn image_input(&self, name: &'static str, image: &Image) -> Input {
        let channels = self.layout.backbone.input_channels();
        let data = image.planes(channels).into_owned();
        Input { name, shape: vec![1, channels, image.height, image.width], data }
    }

    /// M = 0 or N = 0: nothing can match, and ArgMax over an empty axis would fail.
    fn empty_result(&self, keypoints: [&[[f32; 2]]; 2]) -> Option<GraphOutputs> {
        let (m, n) = (keypoints[0].len(), keypoints[1].len());
        if m > 0 && n > 0 {
            return None;
        }
        let aux = self
            .output_names
            .iter()
            .flat_map(|name| {
                self.layout.aux.iter().flat_map(|h| h.outputs.iter().zip([m, n])).find(|(o, _)| *o == name)
            })
            .map(|(name, count)| (name.to_string(), vec![0.0; count]))
            .collect();
        Some(GraphOutputs { matches: Matches::unmatched(m, n), log_assignment: None, aux })
    }

    fn collect(&self, mut outputs: BTreeMap<String, Output>) -> Result<GraphOutputs> {
        let culprit = |name: &str| format!("graph output `{name}`");
        let mut take = |name: &str| {
            outputs.remove(name).map(|o| (name.to_string(), o)).ok_or_else(|| Error::runtime(culprit(name), "missing"))
        };
        let ints = |(name, o): (String, Output)| match o {
            Output::I64(_, v) => Ok(v),
            Output::F32(..) => Err(Error::runtime(culprit(&name), "f32, where i64 was expected")),
        };
        let floats = |(name, o): (String, Output)| match o {
            Output::F32(shape, v) => Ok((shape, v)),
            Output::I64(..) => Err(Error::runtime(culprit(&name), "i64, where f32 was expected")),
        };
        let matches = Matches {
            matches0: ints(take(io::MATCHES[0])?)?,
            matches1: ints(take(io::MATCHES[1])?)?,
            scores0: floats(take(io::MATCHING_SCORES[0])?)?.1,
            scores1: floats(take(io::MATCHING_SCORES[1])?)?.1,
        };
        let log_assignment = take(io::LOG_ASSIGNMENT).ok().map(floats).transpose()?;
        let aux = outputs.into_iter().map(|(k, o)| Ok((k.clone(), floats((k, o))?.1))).collect::<Result<_>>()?;
        Ok(GraphOutputs { matches, log_assignment, aux })
    }
}

#[cfg(feature = "ort")]
fn ort_engine(bytes: &[u8], origin: &str, threads: usize, level: OrtOptimisation) -> Result<Backend> {
    Ok(Backend::Ort(ort::OrtEngine::new(bytes, origin, threads, level)?))
}

#[cfg(not(feature = "ort"))]
fn ort_engine(_: &[u8], _: &str, _: usize, _: OrtOptimisation) -> Result<Backend> {
    Err(without_ort())
}

#[cfg(not(feature = "ort"))]
fn without_ort() -> Error {
    Error::runtime("onnxruntime", "not in this build of man: rebuild with `cargo build --features ort`")
}

/// Keeps memory freed in this process for its next allocations instead of returning it to the
/// system. A tract plan allocates a fresh tensor for each op's output, and at thousands of
/// keypoints many are above glibc's largest mmap threshold: each would be mapped, faulted in
/// page by page and unmapped again, a visible share of the matcher's time (onnxruntime reuses
/// an arena of its own). With glibc's mmap off and its trim threshold at 1 GiB, they come from
/// the heap and stay there. One arena for every thread: the pool threads that run the ops
/// would otherwise allocate in arenas of their own, whose heaps glibc hands back page by page
/// as they shrink.
/// The process keeps its peak memory until it exits, which suits a command-line run: the
/// `man` binary calls this first; a program using the library decides for its own process.
/// Elsewhere than on glibc it does nothing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; glibc serialises it against allocations.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// Whether `runtime` can run here (onnxruntime: built in and its library found), so that
/// long work (a benchmark) can say so before it starts rather than after its tract half.
pub fn check_available(runtime: RuntimeKind) -> Result<()> {
    match runtime {
        RuntimeKind::Tract => Ok(()),
        #[cfg(feature = "ort")]
        RuntimeKind::Ort => ort::check_available(),
        #[cfg(not(feature = "ort"))]
        RuntimeKind::Ort => Err(without_ort()),
    }
}

fn keypoint_input(name: &'static str, keypoints: &[[f32; 2]]) -> Input {
    Input { name, shape: vec![1, keypoints.len(), 2], data: keypoints.iter().flatten().copied().collect() }
}
