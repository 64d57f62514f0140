//! Runtimes for the exported graphs: tract (pure Rust, the default) and onnxruntime (feature
//! `ort`, the cross-check). An `Engine` only runs a graph; `Model` holds what is common:
//! reading the graph's self-description, checking inputs, answering empty inputs, and turning
//! outputs into matches.

#[cfg(feature = "ort")]
pub mod ort;
pub mod tract;

use std::collections::BTreeMap;

use prost::Message;
use tract_onnx::pb;

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::graph::man::GRAPH_KEY;
use crate::graph::GraphKind;
use crate::image::{validate_keypoints, GrayImage};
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

/// Runs one loaded ONNX graph.
pub trait Engine: Send + Sync {
    /// Runs the graph on inputs in graph order; returns outputs by name.
    fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>>;

    /// Runs the graph once, timing every node.
    fn profile(&self, _inputs: Vec<Input>) -> Result<Vec<NodeTime>> {
        Err(Error::Runtime("per-node profiles are only available with tract".into()))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RuntimeKind {
    /// tract, pure Rust.
    Tract,
    /// onnxruntime, loaded from its shared library (build with `--features ort`).
    Ort,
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

/// An exported MAN graph, loaded into a runtime.
pub struct Model {
    pub kind: GraphKind,
    pub config: ModelConfig,
    output_names: Vec<String>,
    engine: Box<dyn Engine>,
}

/// Reads the self-description of a MAN graph: its kind, config and output names.
fn describe(proto: &pb::ModelProto, origin: &str) -> Result<(GraphKind, ModelConfig, Vec<String>)> {
    let meta = |key: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == key)
            .map(|p| p.value.clone())
            .ok_or_else(|| Error::Graph(format!("{origin}: no `{key}` in the ONNX metadata: not a MAN graph")))
    };
    let kind = match meta(GRAPH_KEY)?.as_str() {
        "full" => GraphKind::Full,
        "matcher" => GraphKind::Matcher,
        "backbone" => GraphKind::Backbone,
        other => return Err(Error::Graph(format!("{origin}: unknown graph kind `{other}`"))),
    };
    let config = ModelConfig::from_json(&meta(CONFIG_KEY)?)
        .map_err(|e| Error::Graph(format!("{origin}: embedded config: {e}")))?;
    let graph = proto.graph.as_ref().ok_or_else(|| Error::Graph(format!("{origin}: no graph")))?;
    let outputs = graph.output.iter().map(|o| o.name.clone()).collect();
    Ok((kind, config, outputs))
}

impl Model {
    /// Loads ONNX bytes into a runtime; `origin` names the source in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str, runtime: RuntimeKind, threads: usize) -> Result<Self> {
        let proto =
            pb::ModelProto::decode(bytes).map_err(|e| Error::Graph(format!("{origin}: not an ONNX file ({e})")))?;
        let (kind, config, output_names) = describe(&proto, origin)?;
        let engine: Box<dyn Engine> = match runtime {
            RuntimeKind::Tract => Box::new(tract::TractEngine::new(&proto, origin, threads)?),
            RuntimeKind::Ort => ort_engine(bytes, origin, threads)?,
        };
        Ok(Self { kind, config, output_names, engine })
    }

    pub fn load(path: &std::path::Path, runtime: RuntimeKind, threads: usize) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string(), runtime, threads)
    }

    fn expect_kind(&self, kind: GraphKind) -> Result<()> {
        if self.kind != kind {
            return Err(Error::Input(format!(
                "this is a {} graph; the call needs a {} graph",
                self.kind.name(),
                kind.name()
            )));
        }
        Ok(())
    }

    /// Full graph: images and keypoints → matches.
    pub fn match_images(&self, images: [&GrayImage; 2], keypoints: [&[[f32; 2]]; 2]) -> Result<GraphOutputs> {
        self.expect_kind(GraphKind::Full)?;
        images[0].validate("image0")?;
        images[1].validate("image1")?;
        validate_keypoints(keypoints[0], "keypoints0")?;
        validate_keypoints(keypoints[1], "keypoints1")?;
        if let Some(empty) = self.empty_result(keypoints) {
            return Ok(empty);
        }
        let inputs = vec![
            image_input("image0", images[0]),
            image_input("image1", images[1]),
            keypoint_input("keypoints0", keypoints[0]),
            keypoint_input("keypoints1", keypoints[1]),
        ];
        self.collect(self.engine.run(inputs)?)
    }

    /// Matcher graph: keypoints, descriptors [K·D] row-major and image sizes (W, H) → matches.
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

    /// Matcher graph, as `match_descriptors`, timing every node (tract only).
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
        self.expect_kind(GraphKind::Matcher)?;
        let d = self.config.descriptor_dim;
        for (i, (kp, desc)) in keypoints.iter().zip(descriptors).enumerate() {
            validate_keypoints(kp, &format!("keypoints{i}"))?;
            if desc.len() != kp.len() * d {
                return Err(Error::Input(format!(
                    "descriptors{i}: {} values for {} keypoints of width {d}",
                    desc.len(),
                    kp.len()
                )));
            }
        }
        if keypoints[0].is_empty() || keypoints[1].is_empty() {
            return Ok(None);
        }
        let desc =
            |name, i: usize| Input { name, shape: vec![1, keypoints[i].len(), d], data: descriptors[i].to_vec() };
        let size = |name, (w, h): (f32, f32)| Input { name, shape: vec![1, 2], data: vec![w, h] };
        let inputs = vec![
            keypoint_input("keypoints0", keypoints[0]),
            keypoint_input("keypoints1", keypoints[1]),
            desc("descriptors0", 0),
            desc("descriptors1", 1),
            size("image_size0", image_sizes[0]),
            size("image_size1", image_sizes[1]),
        ];
        Ok(Some(inputs))
    }

    /// Backbone graph: image → dense map ([1, D, h, w], values).
    pub fn dense(&self, image: &GrayImage) -> Result<(Vec<usize>, Vec<f32>)> {
        self.expect_kind(GraphKind::Backbone)?;
        image.validate("image")?;
        let mut outputs = self.engine.run(vec![image_input("image", image)])?;
        match outputs.remove("dense") {
            Some(Output::F32(shape, values)) => Ok((shape, values)),
            _ => Err(Error::Runtime("the backbone graph gave no f32 `dense` output".into())),
        }
    }

    /// Backbone graph, as `dense`, timing every node (tract only).
    pub fn profile_dense(&self, image: &GrayImage) -> Result<Vec<NodeTime>> {
        self.expect_kind(GraphKind::Backbone)?;
        image.validate("image")?;
        self.engine.profile(vec![image_input("image", image)])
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
            .filter(|name| name.starts_with("overlap") || name.starts_with("depth_"))
            .map(|name| (name.clone(), vec![0.0; if name.ends_with('0') { m } else { n }]))
            .collect();
        Some(GraphOutputs { matches: Matches::unmatched(m, n), log_assignment: None, aux })
    }

    fn collect(&self, mut outputs: BTreeMap<String, Output>) -> Result<GraphOutputs> {
        let mut take = |name: &str| {
            outputs.remove(name).ok_or_else(|| Error::Runtime(format!("the graph has no output `{name}`")))
        };
        let ints = |o: Output| match o {
            Output::I64(_, v) => Ok(v),
            Output::F32(..) => Err(Error::Runtime("expected an i64 output".into())),
        };
        let floats = |o: Output| match o {
            Output::F32(shape, v) => Ok((shape, v)),
            Output::I64(..) => Err(Error::Runtime("expected an f32 output".into())),
        };
        let matches = Matches {
            matches0: ints(take("matches0")?)?,
            matches1: ints(take("matches1")?)?,
            scores0: floats(take("matching_scores0")?)?.1,
            scores1: floats(take("matching_scores1")?)?.1,
        };
        let log_assignment = outputs.remove("log_assignment").map(floats).transpose()?;
        let aux = outputs.into_iter().map(|(k, o)| Ok((k, floats(o)?.1))).collect::<Result<_>>()?;
        Ok(GraphOutputs { matches, log_assignment, aux })
    }
}

#[cfg(feature = "ort")]
fn ort_engine(bytes: &[u8], origin: &str, threads: usize) -> Result<Box<dyn Engine>> {
    Ok(Box::new(ort::OrtEngine::new(bytes, origin, threads)?))
}

#[cfg(not(feature = "ort"))]
fn ort_engine(_: &[u8], _: &str, _: usize) -> Result<Box<dyn Engine>> {
    Err(Error::Runtime(
        "this man was built without onnxruntime: rebuild with `cargo build --release --features ort`".into(),
    ))
}

fn image_input(name: &'static str, image: &GrayImage) -> Input {
    Input { name, shape: vec![1, 1, image.height, image.width], data: image.data.clone() }
}

fn keypoint_input(name: &'static str, keypoints: &[[f32; 2]]) -> Input {
    Input { name, shape: vec![1, keypoints.len(), 2], data: keypoints.iter().flatten().copied().collect() }
}
