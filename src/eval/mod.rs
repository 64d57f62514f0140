//! The paper's evaluation protocol (SPEC §7): relative pose on pairs files, homography
//! accuracy on Oxford/HPatches folders, for MAN and the nearest-neighbour baselines.

pub mod baselines;
pub mod pairs;
pub mod report;
pub mod run;
