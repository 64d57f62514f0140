//! Training MAN with the paper's multi-task objective (design §6) on generated scenes: the
//! world and its rendering, the ground truth, the samples, the losses, the optimiser and the
//! training loop, in the order data flows through them.

pub mod data;
pub mod frozen;
pub mod holdout;
pub mod homographic;
pub mod labels;
pub mod loss;
pub mod optim;
pub mod progress;
pub mod scene;
pub mod trainer;
