//! ONNX emission of the MAN graph: a generic builder and one module per SPEC §3 component,
//! in the spec's order, assembled by `man`.

pub mod builder;

pub mod arms;
pub mod aux;
pub mod backbone;
pub mod gnn;
pub mod kenc;
pub mod matcher;
pub mod sampler;
pub mod sinkhorn;

pub mod flops;
pub mod inspect;
pub mod man;

pub use man::{build_graph, encode, ExportOptions, GraphKind};
