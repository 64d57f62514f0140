//! Checkpoint readers and converters: PyTorch `.pth` files read without executing anything,
//! and ALIKE's networks turned into the `alike` backbone (BatchNorm folded).

pub mod alike;
pub mod pickle;
pub mod pth;
