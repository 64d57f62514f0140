//! The eager MAN in candle: the same components as `graph`, same file names, same order.

pub mod layers;

pub mod aliked;
pub mod arms;
pub mod aux;
pub mod backbone;
pub mod gnn;
pub mod kenc;
pub mod matcher;
pub mod sampler;
pub mod sinkhorn;

pub mod man;

pub use man::{Man, Side, WeightParams};
