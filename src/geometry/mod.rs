//! Geometry of correspondences. Knows nothing of the model: it takes points and matches.

pub mod homography;
