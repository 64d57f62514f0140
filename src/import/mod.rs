//! Checkpoint readers and converters: PyTorch `.pth` files read without executing anything,
//! and ALIKE's and ALIKED's networks turned into the `alike` and `aliked` backbones
//! (BatchNorm folded).

pub mod alike;
pub mod aliked;
pub mod backbone;
pub mod pickle;
pub mod pth;
