//! Error type shared by all estimators.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeometryError {
    #[error("too few points: needed {needed}, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("point lists differ in length: {left} vs {right}")]
    LengthMismatch { left: usize, right: usize },
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    #[error("degenerate configuration: {0}")]
    Degenerate(String),
    #[error("RANSAC found no model")]
    NoModel,
}

pub type Result<T> = std::result::Result<T, GeometryError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_problem() {
        let e = GeometryError::TooFewPoints { needed: 5, got: 3 };
        assert_eq!(e.to_string(), "too few points: needed 5, got 3");
        assert_eq!(GeometryError::NoModel.to_string(), "RANSAC found no model");
    }
}
