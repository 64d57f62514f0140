//! tract as the runtime: one model load per process, plans cached per concrete image size
//! (symbolic image plans are several times slower for the CNN, RUNTIME-NOTES), keypoint
//! counts left symbolic, matmuls multithreaded.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use prost::Message;
use tract_onnx::pb;
use tract_onnx::prelude::*;

use super::GraphOutputs;
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::graph::man::GRAPH_KEY;
use crate::graph::GraphKind;
use crate::image::{validate_keypoints, GrayImage};
use crate::matches::Matches;
use crate::weights::CONFIG_KEY;

type Plan = Arc<TypedRunnableModel>;

/// An exported MAN graph loaded into tract.
pub struct TractModel {
    pub kind: GraphKind,
    pub config: ModelConfig,
    output_names: Vec<String>,
    typed: TypedModel,
    threads: usize,
    plans: Mutex<HashMap<Vec<usize>, Plan>>,
}

fn tract_err(context: &str) -> impl Fn(TractError) -> Error + '_ {
    move |e| Error::Runtime(format!("{context}: {e:#}"))
}

/// Reads the self-description of a MAN graph: its kind, config and output names.
pub fn describe(
    proto: &pb::ModelProto,
    origin: &str,
) -> Result<(GraphKind, ModelConfig, Vec<String>)> {
    let meta = |key: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == key)
            .map(|p| p.value.clone())
            .ok_or_else(|| {
                Error::Graph(format!(
                    "{origin}: no `{key}` in the ONNX metadata: not a MAN graph"
                ))
            })
    };
    let kind = match meta(GRAPH_KEY)?.as_str() {
        "full" => GraphKind::Full,
        "matcher" => GraphKind::Matcher,
        "backbone" => GraphKind::Backbone,
        other => {
            return Err(Error::Graph(format!(
                "{origin}: unknown graph kind `{other}`"
            )))
        }
    };
    let config = ModelConfig::from_json(&meta(CONFIG_KEY)?)
        .map_err(|e| Error::Graph(format!("{origin}: embedded config: {e}")))?;
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| Error::Graph(format!("{origin}: no graph")))?;
    let outputs = graph.output.iter().map(|o| o.name.clone()).collect();
    Ok((kind, config, outputs))
}

impl TractModel {
    /// Loads ONNX bytes; `origin` names the source in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str, threads: usize) -> Result<Self> {
        let proto = pb::ModelProto::decode(bytes)
            .map_err(|e| Error::Graph(format!("{origin}: not an ONNX file ({e})")))?;
        let (kind, config, output_names) = describe(&proto, origin)?;
        let typed = tract_onnx::onnx()
            .model_for_proto_model(&proto)
            .and_then(|m| m.into_typed())
            .and_then(|m| m.into_decluttered())
            .map_err(tract_err(origin))?;
        Ok(Self {
            kind,
            config,
            output_names,
            typed,
            threads: threads.max(1),
            plans: Mutex::new(HashMap::new()),
        })
    }

    pub fn load(path: &std::path::Path, threads: usize) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string(), threads)
    }

    /// The plan for these image sizes (empty for the matcher graph), built once.
    fn plan(&self, image_dims: &[(&str, usize)]) -> Result<Plan> {
        let key: Vec<usize> = image_dims.iter().map(|(_, v)| *v).collect();
        if let Some(plan) = self.plans.lock().expect("plan cache").get(&key) {
            return Ok(plan.clone());
        }
        let subs: HashMap<Symbol, TDim> = image_dims
            .iter()
            .map(|(name, v)| (self.typed.sym(name), TDim::Val(*v as i64)))
            .collect();
        let options = RunOptions {
            executor: Some(tract_linalg::multithread::Executor::multithread(
                self.threads,
            )),
            ..Default::default()
        };
        let plan = self
            .typed
            .set_symbols(&subs)
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable_with_options(&options))
            .map_err(tract_err("optimising the graph"))?;
        self.plans
            .lock()
            .expect("plan cache")
            .insert(key, plan.clone());
        Ok(plan)
    }

    fn run(&self, plan: &Plan, inputs: TVec<TValue>) -> Result<BTreeMap<String, Tensor>> {
        let outputs = plan.run(inputs).map_err(tract_err("running the graph"))?;
        Ok(self
            .output_names
            .iter()
            .cloned()
            .zip(outputs.into_iter().map(|t| t.into_tensor()))
            .collect())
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
    pub fn match_images(
        &self,
        images: [&GrayImage; 2],
        keypoints: [&[[f32; 2]]; 2],
    ) -> Result<GraphOutputs> {
        self.expect_kind(GraphKind::Full)?;
        images[0].validate("image0")?;
        images[1].validate("image1")?;
        validate_keypoints(keypoints[0], "keypoints0")?;
        validate_keypoints(keypoints[1], "keypoints1")?;
        if let Some(empty) = self.empty_result(keypoints) {
            return Ok(empty);
        }
        let plan = self.plan(&[
            ("H0", images[0].height),
            ("W0", images[0].width),
            ("H1", images[1].height),
            ("W1", images[1].width),
        ])?;
        let inputs = tvec![
            image_tensor(images[0])?,
            image_tensor(images[1])?,
            keypoint_tensor(keypoints[0])?,
            keypoint_tensor(keypoints[1])?,
        ];
        self.collect(self.run(&plan, inputs)?)
    }

    /// Matcher graph: keypoints, descriptors [K·D] row-major and image sizes (W, H) → matches.
    pub fn match_descriptors(
        &self,
        keypoints: [&[[f32; 2]]; 2],
        descriptors: [&[f32]; 2],
        image_sizes: [(f32, f32); 2],
    ) -> Result<GraphOutputs> {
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
        if let Some(empty) = self.empty_result(keypoints) {
            return Ok(empty);
        }
        let plan = self.plan(&[])?;
        let desc =
            |i: usize| -> Result<TValue> { shaped(&[1, keypoints[i].len(), d], descriptors[i]) };
        let size = |(w, h): (f32, f32)| shaped(&[1, 2], &[w, h]);
        let inputs = tvec![
            keypoint_tensor(keypoints[0])?,
            keypoint_tensor(keypoints[1])?,
            desc(0)?,
            desc(1)?,
            size(image_sizes[0])?,
            size(image_sizes[1])?,
        ];
        self.collect(self.run(&plan, inputs)?)
    }

    /// Backbone graph: image → dense map ([1, D, h, w], values).
    pub fn dense(&self, image: &GrayImage) -> Result<(Vec<usize>, Vec<f32>)> {
        self.expect_kind(GraphKind::Backbone)?;
        image.validate("image")?;
        let plan = self.plan(&[("H", image.height), ("W", image.width)])?;
        let outputs = self.run(&plan, tvec![image_tensor(image)?])?;
        let dense = &outputs["dense"];
        Ok((dense.shape().to_vec(), float_values(dense)?))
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
            .map(|name| {
                (
                    name.clone(),
                    vec![0.0; if name.ends_with('0') { m } else { n }],
                )
            })
            .collect();
        Some(GraphOutputs {
            matches: Matches::unmatched(m, n),
            log_assignment: None,
            aux,
        })
    }

    fn collect(&self, mut outputs: BTreeMap<String, Tensor>) -> Result<GraphOutputs> {
        let mut take = |name: &str| {
            outputs
                .remove(name)
                .ok_or_else(|| Error::Runtime(format!("the graph has no output `{name}`")))
        };
        let matches = Matches {
            matches0: int_values(&take("matches0")?)?,
            matches1: int_values(&take("matches1")?)?,
            scores0: float_values(&take("matching_scores0")?)?,
            scores1: float_values(&take("matching_scores1")?)?,
        };
        let log_assignment = match outputs.remove("log_assignment") {
            Some(t) => Some((t.shape().to_vec(), float_values(&t)?)),
            None => None,
        };
        let aux = outputs
            .iter()
            .map(|(k, t)| Ok((k.clone(), float_values(t)?)))
            .collect::<Result<_>>()?;
        Ok(GraphOutputs {
            matches,
            log_assignment,
            aux,
        })
    }
}

fn shaped(shape: &[usize], data: &[f32]) -> Result<TValue> {
    Tensor::from_shape(shape, data)
        .map(|t| t.into_tvalue())
        .map_err(tract_err("building an input tensor"))
}

fn image_tensor(image: &GrayImage) -> Result<TValue> {
    shaped(&[1, 1, image.height, image.width], &image.data)
}

fn keypoint_tensor(keypoints: &[[f32; 2]]) -> Result<TValue> {
    let flat: Vec<f32> = keypoints.iter().flatten().copied().collect();
    shaped(&[1, keypoints.len(), 2], &flat)
}

fn values<D: Datum + Copy>(t: &Tensor) -> Result<Vec<D>> {
    let read = tract_err("reading an output");
    let cast = t.cast_to::<D>().map_err(&read)?;
    let view = cast.to_plain_array_view::<D>().map_err(&read)?;
    Ok(view.iter().copied().collect())
}

fn float_values(t: &Tensor) -> Result<Vec<f32>> {
    values::<f32>(t)
}

fn int_values(t: &Tensor) -> Result<Vec<i64>> {
    values::<i64>(t)
}
