//! Image collections for structure-from-motion, in the formats hloc and COLMAP read: which
//! pairs to match, every image's features, every pair's matches, and a COLMAP database.

pub mod collection;
pub mod colmap;
pub mod features;
pub mod h5;
pub mod jobs;
pub mod matching;
pub mod pairs;
