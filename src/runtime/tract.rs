//! tract as the runtime: the graph is loaded once, plans are cached per concrete image size
//! (symbolic image plans are several times slower for the CNN, RUNTIME-NOTES), keypoint
//! counts stay symbolic, and matmuls run multithreaded.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use tract_onnx::pb;
use tract_onnx::prelude::*;

use super::{Engine, Input, Output};
use crate::error::{Error, Result};

type Plan = Arc<TypedRunnableModel>;

pub struct TractEngine {
    typed: TypedModel,
    /// Output names, and whether each is declared i64 (tract may hand back another integer
    /// type, e.g. TDim, for values it derived from shapes).
    outputs: Vec<(String, bool)>,
    threads: usize,
    plans: Mutex<HashMap<Vec<usize>, Plan>>,
}

fn tract_err(context: &str) -> impl Fn(TractError) -> Error + '_ {
    move |e| Error::Runtime(format!("{context}: {e:#}"))
}

/// The symbols of an image input's H and W: `image0` → (H0, W0), `image` → (H, W).
fn image_symbols(input: &str) -> Option<(String, String)> {
    let suffix = input.strip_prefix("image").filter(|s| s.chars().all(|c| c.is_ascii_digit()))?;
    Some((format!("H{suffix}"), format!("W{suffix}")))
}

impl TractEngine {
    pub fn new(proto: &pb::ModelProto, origin: &str, threads: usize) -> Result<Self> {
        let typed = tract_onnx::onnx()
            .model_for_proto_model(proto)
            .and_then(|m| m.into_typed())
            .and_then(|m| m.into_decluttered())
            .map_err(tract_err(origin))?;
        let outputs = proto
            .graph
            .iter()
            .flat_map(|g| &g.output)
            .map(|o| {
                let is_i64 = matches!(
                    o.r#type.as_ref().and_then(|t| t.value.as_ref()),
                    Some(pb::type_proto::Value::TensorType(t)) if t.elem_type == pb::tensor_proto::DataType::Int64 as i32
                );
                (o.name.clone(), is_i64)
            })
            .collect();
        Ok(Self { typed, outputs, threads: threads.max(1), plans: Mutex::new(HashMap::new()) })
    }

    /// The plan for the image sizes of these inputs, optimised once per size.
    fn plan(&self, inputs: &[Input]) -> Result<Plan> {
        let images: Vec<(&Input, (String, String))> =
            inputs.iter().filter_map(|i| image_symbols(i.name).map(|s| (i, s))).collect();
        let key: Vec<usize> = images.iter().flat_map(|(i, _)| i.shape[2..].to_vec()).collect();
        if let Some(plan) = self.plans.lock().expect("plan cache").get(&key) {
            return Ok(plan.clone());
        }
        let mut subs = HashMap::new();
        for (input, (h, w)) in &images {
            subs.insert(self.typed.sym(h), TDim::Val(input.shape[2] as i64));
            subs.insert(self.typed.sym(w), TDim::Val(input.shape[3] as i64));
        }
        let options = RunOptions {
            executor: Some(tract_linalg::multithread::Executor::multithread(self.threads)),
            ..Default::default()
        };
        let plan = self
            .typed
            .set_symbols(&subs)
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable_with_options(&options))
            .map_err(tract_err("optimising the graph"))?;
        self.plans.lock().expect("plan cache").insert(key, plan.clone());
        Ok(plan)
    }
}

impl Engine for TractEngine {
    fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>> {
        let plan = self.plan(&inputs)?;
        let values = inputs
            .into_iter()
            .map(|i| Tensor::from_shape(&i.shape, &i.data).map(|t| t.into_tvalue()))
            .collect::<TractResult<TVec<_>>>()
            .map_err(tract_err("building an input tensor"))?;
        let outputs = plan.run(values).map_err(tract_err("running the graph"))?;
        self.outputs.iter().zip(outputs).map(|((name, is_i64), t)| Ok((name.clone(), output(&t, *is_i64)?))).collect()
    }
}

fn output(t: &Tensor, is_i64: bool) -> Result<Output> {
    let read = tract_err("reading an output");
    let shape = t.shape().to_vec();
    Ok(if is_i64 {
        let cast = t.cast_to::<i64>().map_err(&read)?;
        Output::I64(shape, cast.to_plain_array_view::<i64>().map_err(&read)?.iter().copied().collect())
    } else {
        let cast = t.cast_to::<f32>().map_err(&read)?;
        Output::F32(shape, cast.to_plain_array_view::<f32>().map_err(&read)?.iter().copied().collect())
    })
}
