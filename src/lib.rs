//! `man`: a compiler and runtime for MAN, the detector-oblivious Multi-Arm Network for
//! keypoint matching. See SPEC.md for the model; the modules follow its sections.

pub mod config;
pub mod error;
pub mod weights;

pub mod graph;

pub use config::ModelConfig;
pub use error::{Error, Result};
pub use weights::Weights;
pub mod eager;
pub mod image;
pub mod matches;
pub mod runtime;
