//! Images in and pictures out: loading and resizing, detectors, keypoint files, visualisation.

pub mod detect;
pub mod dkd;
pub mod keypoints;
pub mod load;
pub mod rotation;
pub mod synthetic;
pub mod viz;
