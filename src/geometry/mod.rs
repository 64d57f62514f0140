//! Two-view geometry on faer: essential matrix and homography estimation (minimal solvers +
//! RANSAC), relative pose recovery and the evaluation metrics of design §7. It knows nothing of
//! the model: it takes points and matches.

pub mod error;
pub mod essential;
pub mod homography;
pub(crate) mod linalg;
pub mod metrics;
mod ransac;
#[cfg(test)]
mod test_support;

pub use error::{GeometryError, Result};
pub use linalg::Mat3;
