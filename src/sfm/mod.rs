//! Image collections for structure-from-motion: which pairs to match. (Features, matches
//! and the COLMAP database are to come, see the SfM issue.)

pub mod pairs;
