//! The hand-written inner loops of `man`'s tract kernels (`src/runtime/kernels`) that no
//! kernel crate at hand provides: matrix products on packed panels, Winograd and direct
//! convolutions, attention heads, the Sinkhorn sweep, pooling, argmax and element-wise loops
//! over rows.
//!
//! They live in a crate of their own so that they are built at opt-level 3 without debug
//! assertions in every profile (see the workspace's `Cargo.toml`): `man` itself builds at
//! opt-level 1 with debug assertions for the test suite, where these loops are not vectorised
//! and every unaligned load carries a check.
//!
//! Each family of routines has a module, with its vector forms where it has them (AVX2 and
//! FMA, AVX-512), the portable form they are tested against, the choice between them at run
//! time by [`level`], and its tests. Everything public is re-exported here.

mod attention;
mod direct_conv;
mod dispatch;
mod elementwise;
mod gemm;
mod pooling;
mod reductions;
mod sweep;
mod winograd;

pub use attention::{attend, attend_portable, shifted_exp, shifted_exp_portable, PackedHead};
pub use direct_conv::{conv_row, conv_row_portable, pad_row, PackedFilters, Window, CONV_CHANNELS};
pub use dispatch::{level, Level};
pub use elementwise::{add, add_squares, axpy, gather, mul, resample_row, scale};
pub use gemm::{multiply, multiply_parts, multiply_portable, Bias, Panels, Strided};
pub use pooling::max_pool_row;
pub use reductions::{argmax_update, row_argmax};
pub use sweep::{row_sweep_kernel, row_sweep_portable, RowSweep};
pub use winograd::{
    winograd_tiles, Output, PaddedImage, WinogradFilters, WinogradScratch, BLOCK as WINOGRAD_BLOCK,
    POSITIONS as WINOGRAD_POSITIONS,
};
