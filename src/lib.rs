//! `man`: a compiler and runtime for MAN, the detector-oblivious Multi-Arm Network for
//! keypoint matching. See docs/design.md for the model; the modules follow the data flow:
//! config and weights → graph (ONNX) or eager model → runtime → matches → geometry.

pub mod choice;
pub mod config;
pub mod error;
pub mod layout;
pub mod limits;
pub mod weights;

pub mod bench;
pub mod eager;
pub mod eval;
pub mod graph;
pub mod runtime;

pub mod geometry;
pub mod image;
pub mod import;
pub mod matches;
pub mod output;
pub mod pipeline;
pub mod sfm;
pub mod train;
pub mod vision;

#[cfg(test)]
mod testing;

pub use config::ModelConfig;
pub use error::{Error, Result};
pub use weights::Weights;
