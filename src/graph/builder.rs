//! A small ONNX graph builder on the prost messages of `tract_onnx::pb`: values, nodes,
//! initializers, named dynamic dims and name scopes that mirror the spec's component names.
//! It knows ONNX, not MAN: the components in the sibling modules use it.

use tract_onnx::pb;
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::tensor_shape_proto::{dimension, Dimension};

use crate::error::{Error, Result};
use crate::layout::{Layout, Mlp};
use crate::weights::{Param, Weights};

/// Opsets the builder can emit. Only the reduce ops differ in this range (axes moved from an
/// attribute to an input at 18).
pub const OPSETS: std::ops::RangeInclusive<i64> = 17..=21;
pub const DEFAULT_OPSET: i64 = 17;

/// A tensor in the graph, by name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Value(pub String);

/// A dimension of a graph input or output: fixed, or a named dynamic dim.
#[derive(Clone, Copy, Debug)]
pub enum Dim {
    Fixed(i64),
    Named(&'static str),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
    /// For the few divisions that must round as f32 division does (see `aliked`).
    F64,
}

impl Elem {
    fn onnx(self) -> i32 {
        match self {
            Elem::F32 => DataType::Float as i32,
            Elem::I64 => DataType::Int64 as i32,
            Elem::F64 => DataType::Double as i32,
        }
    }
}

/// A node attribute.
pub enum Attr {
    Int(i64),
    Float(f32),
    Ints(Vec<i64>),
    Str(&'static str),
}

pub struct GraphBuilder<'w> {
    pub opset: i64,
    weights: &'w Weights,
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    inputs: Vec<pb::ValueInfoProto>,
    outputs: Vec<pb::ValueInfoProto>,
    scope: Vec<String>,
    counter: usize,
}

fn tensor_type(elem: Elem, dims: &[Dim]) -> pb::TypeProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: String::new(),
            value: Some(match d {
                Dim::Fixed(v) => dimension::Value::DimValue(*v),
                Dim::Named(s) => dimension::Value::DimParam(s.to_string()),
            }),
        })
        .collect();
    pb::TypeProto {
        denotation: String::new(),
        value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
            elem_type: elem.onnx(),
            shape: Some(pb::TensorShapeProto { dim }),
        })),
    }
}

fn value_info(name: &str, elem: Elem, dims: &[Dim], doc: &str) -> pb::ValueInfoProto {
    pb::ValueInfoProto { name: name.to_string(), r#type: Some(tensor_type(elem, dims)), doc_string: doc.to_string() }
}

/// The IR version that goes with an opset (ONNX's versioning table).
fn ir_version(opset: i64) -> i64 {
    match opset {
        ..=18 => 8,
        19 | 20 => 9,
        _ => 10,
    }
}

impl<'w> GraphBuilder<'w> {
    pub fn new(weights: &'w Weights, opset: i64) -> Result<Self> {
        if !OPSETS.contains(&opset) {
            return Err(Error::graph(
                "",
                format!("opset {opset} is not supported: choose {} to {}", OPSETS.start(), OPSETS.end()),
            ));
        }
        Ok(Self {
            opset,
            weights,
            nodes: Vec::new(),
            initializers: Vec::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            scope: Vec::new(),
            counter: 0,
        })
    }

    pub fn weights(&self) -> &'w Weights {
        self.weights
    }

    /// The model's structure (design §3), as `layout` derives it from the config.
    pub fn layout(&self) -> &'w Layout {
        &self.weights.layout
    }

    /// Runs `body` with every node it adds named under `name` (e.g. `gnn.3/MatMul_17`).
    pub fn scoped<R>(&mut self, name: impl Into<String>, body: impl FnOnce(&mut Self) -> R) -> R {
        self.scope.push(name.into());
        let result = body(self);
        self.scope.pop();
        result
    }

    fn fresh_name(&mut self, what: &str) -> String {
        self.counter += 1;
        if self.scope.is_empty() {
            format!("{what}_{}", self.counter)
        } else {
            format!("{}/{what}_{}", self.scope.join("/"), self.counter)
        }
    }

    pub fn input(&mut self, name: &str, elem: Elem, dims: &[Dim], doc: &str) -> Value {
        self.inputs.push(value_info(name, elem, dims, doc));
        Value(name.to_string())
    }

    /// Declares `value` a graph output under `name`.
    pub fn output(&mut self, value: &Value, name: &str, elem: Elem, dims: &[Dim], doc: &str) {
        self.nodes.push(pb::NodeProto {
            input: vec![value.0.clone()],
            output: vec![name.to_string()],
            name: format!("output/{name}"),
            op_type: "Identity".into(),
            ..Default::default()
        });
        self.outputs.push(value_info(name, elem, dims, doc));
    }

    /// The parameter `name` of the weights, as an initializer of that name.
    pub fn param(&mut self, name: &str) -> Value {
        if !self.initializers.iter().any(|t| t.name == name) {
            let Param { shape, data } = self.weights.get(name);
            self.initializers.push(float_tensor(name, shape, data));
        }
        Value(name.to_string())
    }

    /// An initializer computed from parameters at build time (e.g. stacked projections),
    /// named after them; built once.
    pub fn derived(&mut self, name: &str, shape: &[usize], data: &[f32]) -> Value {
        if !self.initializers.iter().any(|t| t.name == name) {
            self.initializers.push(float_tensor(name, shape, data));
        }
        Value(name.to_string())
    }

    pub fn const_f32(&mut self, shape: &[usize], data: &[f32]) -> Value {
        let name = self.fresh_name("const");
        self.initializers.push(float_tensor(&name, shape, data));
        Value(name)
    }

    pub fn scalar(&mut self, v: f32) -> Value {
        self.const_f32(&[], &[v])
    }

    pub fn const_i64(&mut self, data: &[i64]) -> Value {
        self.const_i64_shaped(&[data.len() as i64], data)
    }

    /// A rank-0 i64, for inputs that must be scalars in tract (e.g. CumSum's axis).
    pub fn scalar_i64(&mut self, v: i64) -> Value {
        self.const_i64_shaped(&[], &[v])
    }

    fn const_i64_shaped(&mut self, dims: &[i64], data: &[i64]) -> Value {
        let name = self.fresh_name("const");
        self.initializers.push(pb::TensorProto {
            dims: dims.to_vec(),
            data_type: DataType::Int64 as i32,
            int64_data: data.to_vec(),
            name: name.clone(),
            ..Default::default()
        });
        Value(name)
    }

    /// Adds a node (every node here has one output). An input `Value("")` is an omitted
    /// optional input.
    pub fn op(&mut self, op_type: &str, inputs: &[&Value], attrs: Vec<(&str, Attr)>) -> Value {
        let name = self.fresh_name(op_type);
        let output = format!("{name}:0");
        let attribute = attrs
            .into_iter()
            .map(|(key, attr)| {
                let mut a = pb::AttributeProto { name: key.to_string(), ..Default::default() };
                match attr {
                    Attr::Int(i) => (a.r#type, a.i) = (AttributeType::Int as i32, i),
                    Attr::Float(f) => (a.r#type, a.f) = (AttributeType::Float as i32, f),
                    Attr::Ints(v) => (a.r#type, a.ints) = (AttributeType::Ints as i32, v),
                    Attr::Str(s) => (a.r#type, a.s) = (AttributeType::String as i32, s.as_bytes().to_vec()),
                }
                a
            })
            .collect();
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|v| v.0.clone()).collect(),
            output: vec![output.clone()],
            name,
            op_type: op_type.to_string(),
            attribute,
            ..Default::default()
        });
        Value(output)
    }

    pub fn finish(self, name: &str, doc: &str, metadata: Vec<(String, String)>) -> pb::ModelProto {
        pb::ModelProto {
            ir_version: ir_version(self.opset),
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: self.opset }],
            producer_name: "man".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: doc.to_string(),
            graph: Some(pb::GraphProto {
                node: self.nodes,
                name: name.to_string(),
                initializer: self.initializers,
                doc_string: doc.to_string(),
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            metadata_props: metadata
                .into_iter()
                .map(|(key, value)| pb::StringStringEntryProto { key, value })
                .collect(),
            ..Default::default()
        }
    }

    // Op helpers, named after the ONNX ops they emit.

    pub fn add(&mut self, a: &Value, b: &Value) -> Value {
        self.op("Add", &[a, b], vec![])
    }
    pub fn sub(&mut self, a: &Value, b: &Value) -> Value {
        self.op("Sub", &[a, b], vec![])
    }
    pub fn mul(&mut self, a: &Value, b: &Value) -> Value {
        self.op("Mul", &[a, b], vec![])
    }
    pub fn div(&mut self, a: &Value, b: &Value) -> Value {
        self.op("Div", &[a, b], vec![])
    }
    pub fn matmul(&mut self, a: &Value, b: &Value) -> Value {
        self.op("MatMul", &[a, b], vec![])
    }
    pub fn unary(&mut self, op_type: &str, x: &Value) -> Value {
        self.op(op_type, &[x], vec![])
    }
    pub fn cast(&mut self, x: &Value, to: Elem) -> Value {
        self.op("Cast", &[x], vec![("to", Attr::Int(to.onnx() as i64))])
    }
    pub fn transpose(&mut self, x: &Value, perm: &[i64]) -> Value {
        self.op("Transpose", &[x], vec![("perm", Attr::Ints(perm.to_vec()))])
    }
    pub fn reshape(&mut self, x: &Value, shape: &[i64]) -> Value {
        let shape = self.const_i64(shape);
        self.op("Reshape", &[x, &shape], vec![])
    }
    pub fn unsqueeze(&mut self, x: &Value, axes: &[i64]) -> Value {
        let axes = self.const_i64(axes);
        self.op("Unsqueeze", &[x, &axes], vec![])
    }
    pub fn concat(&mut self, parts: &[&Value], axis: i64) -> Value {
        self.op("Concat", parts, vec![("axis", Attr::Int(axis))])
    }
    pub fn gather(&mut self, x: &Value, indices: &Value, axis: i64) -> Value {
        self.op("Gather", &[x, indices], vec![("axis", Attr::Int(axis))])
    }
    pub fn slice(&mut self, x: &Value, starts: &[i64], ends: &[i64], axes: &[i64]) -> Value {
        let (s, e, a) = (self.const_i64(starts), self.const_i64(ends), self.const_i64(axes));
        self.op("Slice", &[x, &s, &e, &a], vec![])
    }
    /// Float shape of `x`: tract mixes shape values and data only in float (RUNTIME-NOTES).
    pub fn shape_f32(&mut self, x: &Value) -> Value {
        let shape = self.op("Shape", &[x], vec![]);
        self.cast(&shape, Elem::F32)
    }

    /// Dims `start..end` of the shape of `x`, as an i64 vector (for Expand).
    pub fn dims(&mut self, x: &Value, start: i64, end: i64) -> Value {
        let shape = self.op("Shape", &[x], vec![]);
        self.slice(&shape, &[start], &[end], &[0])
    }
    pub fn expand(&mut self, x: &Value, shape: &Value) -> Value {
        self.op("Expand", &[x, shape], vec![])
    }

    /// ReduceMax / ReduceMin / ReduceSum over `axes`; where the axes go depends on the opset.
    pub fn reduce(&mut self, op_type: &str, x: &Value, axes: &[i64], keepdims: bool) -> Value {
        let keep = ("keepdims", Attr::Int(keepdims as i64));
        if op_type == "ReduceSum" || self.opset >= 18 {
            let axes = self.const_i64(axes);
            self.op(op_type, &[x, &axes], vec![keep])
        } else {
            self.op(op_type, &[x], vec![("axes", Attr::Ints(axes.to_vec())), keep])
        }
    }

    /// `log Σ exp(x)` over the last axis, max-shifted. ReduceLogSumExp is not used: tract
    /// computes it without the shift and overflows above ~88 (RUNTIME-NOTES).
    pub fn log_sum_exp_last(&mut self, x: &Value) -> Value {
        let max = self.reduce("ReduceMax", x, &[-1], true);
        let shifted = self.sub(x, &max);
        let exp = self.unary("Exp", &shifted);
        let sum = self.reduce("ReduceSum", &exp, &[-1], true);
        let log = self.unary("Log", &sum);
        self.add(&log, &max)
    }

    /// `x · Wᵀ + b` for the Linear parameters `prefix.{weight,bias}`, x of shape [rows, in].
    pub fn linear(&mut self, x: &Value, prefix: &str) -> Value {
        let w = self.param(&format!("{prefix}.weight"));
        let b = self.param(&format!("{prefix}.bias"));
        self.op("Gemm", &[x, &w, &b], vec![("transB", Attr::Int(1))])
    }

    /// An MLP of the layout: ReLU between layers, none after the last.
    pub fn mlp(&mut self, x: &Value, mlp: &Mlp) -> Value {
        let mut h = x.clone();
        for (i, (prefix, _, _)) in mlp.layers().enumerate() {
            if i > 0 {
                h = self.unary("Relu", &h);
            }
            h = self.linear(&h, &prefix);
        }
        h
    }
}

fn float_tensor(name: &str, shape: &[usize], data: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        dims: shape.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        name: name.to_string(),
        ..Default::default()
    }
}

/// Runs small graphs in tract, for the components' own tests.
#[cfg(test)]
pub(crate) mod testing {
    use tract_onnx::prelude::*;

    use super::{Dim, Elem, GraphBuilder, Value, DEFAULT_OPSET};
    use crate::weights::Weights;

    const DIMS: [&str; 4] = ["d0", "d1", "d2", "d3"];

    /// Builds a graph on f32 `inputs` (name, shape, values) whose outputs `body` returns as
    /// (value, rank), runs it in tract, and returns every output as f32 with its shape.
    pub fn run(
        weights: &Weights,
        inputs: &[(&str, &[usize], &[f32])],
        body: impl FnOnce(&mut GraphBuilder, &[Value]) -> Vec<(Value, usize)>,
    ) -> Vec<(Vec<usize>, Vec<f32>)> {
        let mut g = GraphBuilder::new(weights, DEFAULT_OPSET).unwrap();
        let values: Vec<Value> = inputs
            .iter()
            .map(|(name, shape, _)| {
                let dims: Vec<Dim> = shape.iter().map(|&d| Dim::Fixed(d as i64)).collect();
                g.input(name, Elem::F32, &dims, "")
            })
            .collect();
        for (i, (value, rank)) in body(&mut g, &values).into_iter().enumerate() {
            let value = g.cast(&value, Elem::F32);
            let dims: Vec<Dim> = DIMS[..rank].iter().map(|&d| Dim::Named(d)).collect();
            g.output(&value, &format!("out{i}"), Elem::F32, &dims, "");
        }
        let proto = g.finish("test", "", Vec::new());
        let plan = tract_onnx::onnx()
            .model_for_proto_model(&proto)
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .unwrap();
        let tensors = inputs.iter().map(|(_, shape, data)| Tensor::from_shape(shape, data).unwrap().into()).collect();
        plan.run(tensors)
            .unwrap()
            .iter()
            .map(|t| (t.shape().to_vec(), t.to_plain_array_view::<f32>().unwrap().iter().copied().collect()))
            .collect()
    }

    pub fn close(got: &[f32], expected: &[f32], tolerance: f32) -> bool {
        got.len() == expected.len() && got.iter().zip(expected).all(|(a, b)| (a - b).abs() <= tolerance)
    }
}
