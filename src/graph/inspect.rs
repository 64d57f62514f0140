//! A readable summary of an ONNX file: what `man inspect` prints.

use std::collections::BTreeMap;
use std::fmt;

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::tensor_shape_proto::dimension;

use crate::error::{Error, Result};

pub struct Summary {
    pub graph_name: String,
    pub opsets: Vec<(String, i64)>,
    pub inputs: Vec<(String, String)>,
    pub outputs: Vec<(String, String)>,
    pub nodes: usize,
    pub op_counts: BTreeMap<String, usize>,
    pub parameters: usize,
    pub metadata: Vec<(String, String)>,
    pub doc: String,
}

fn type_string(info: &pb::ValueInfoProto) -> String {
    let Some(pb::type_proto::Value::TensorType(t)) = info.r#type.as_ref().and_then(|t| t.value.as_ref()) else {
        return "?".into();
    };
    let elem = pb::tensor_proto::DataType::try_from(t.elem_type)
        .map(|d| d.as_str_name().to_lowercase())
        .unwrap_or_else(|_| "?".into());
    let dims: Vec<String> = t
        .shape
        .iter()
        .flat_map(|s| &s.dim)
        .map(|d| match &d.value {
            Some(dimension::Value::DimValue(v)) => v.to_string(),
            Some(dimension::Value::DimParam(p)) => p.clone(),
            None => "?".into(),
        })
        .collect();
    format!("{elem} [{}]", dims.join(", "))
}

pub fn summarize(bytes: &[u8], origin: &str) -> Result<Summary> {
    let model = pb::ModelProto::decode(bytes).map_err(|e| Error::graph(origin, format!("not an ONNX file ({e})")))?;
    // An empty file decodes as an empty message: it is no model.
    let graph = model.graph.ok_or_else(|| Error::graph(origin, "not an ONNX model (no graph in it)"))?;
    let mut op_counts = BTreeMap::new();
    for node in &graph.node {
        *op_counts.entry(node.op_type.clone()).or_insert(0) += 1;
    }
    let parameters = graph.initializer.iter().map(|t| t.dims.iter().product::<i64>().max(0) as usize).sum();
    Ok(Summary {
        graph_name: graph.name.clone(),
        opsets: model.opset_import.iter().map(|o| (o.domain.clone(), o.version)).collect(),
        inputs: graph.input.iter().map(|i| (i.name.clone(), type_string(i))).collect(),
        outputs: graph.output.iter().map(|o| (o.name.clone(), type_string(o))).collect(),
        nodes: graph.node.len(),
        op_counts,
        parameters,
        metadata: model.metadata_props.iter().map(|p| (p.key.clone(), p.value.clone())).collect(),
        doc: model.doc_string,
    })
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        writeln!(f, "graph      {}", self.graph_name)?;
        for (domain, version) in &self.opsets {
            let domain = if domain.is_empty() { "ai.onnx" } else { domain };
            writeln!(f, "opset      {domain} {version}")?;
        }
        writeln!(f, "nodes      {}", self.nodes)?;
        writeln!(f, "parameters {} (initializer values)", self.parameters)?;
        writeln!(f, "inputs")?;
        for (name, ty) in &self.inputs {
            writeln!(f, "  {name:<18} {ty}")?;
        }
        writeln!(f, "outputs")?;
        for (name, ty) in &self.outputs {
            writeln!(f, "  {name:<18} {ty}")?;
        }
        let ops: Vec<String> = self.op_counts.iter().map(|(op, n)| format!("{op} {n}")).collect();
        writeln!(f, "ops        {}", ops.join(", "))?;
        writeln!(f, "doc        {}", self.doc)?;
        for (key, value) in &self.metadata {
            writeln!(f, "metadata   {key} = {value}")?;
        }
        Ok(())
    }
}
