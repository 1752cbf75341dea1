//! The CPU engine under the layers: custom candle ops whose forward and backward run on
//! hand-laid-out GEMMs and AVX-512 kernels, each differentiable to the order the gradient
//! penalty needs. Other devices and dtypes fall back to candle's own ops.
//!
//! From the bottom up (no file uses one above it):
//! - `elem`, `geom`, `gemm`, `flag`, [`awake`], [`bias`], [`composed`]: the element types, a
//!   convolution's sizes, the GEMM wrapper, scoped thread-local switches, a pool kept awake
//!   through a pass, the bias ops, and the composed forms of the fused ops (their definition
//!   and fallback);
//! - `layout`, `im2col`, `implicit`, `avx512` (the direct and gathered-GEMM kernels),
//!   [`winograd`]: the ways a convolution is laid out as arithmetic;
//! - `drivers`: forward, input gradient and weight gradient of a 2D convolution on them;
//! - `partials`, [`conv2d`], [`gathered_conv2d`], `direct3d`, [`conv3d`], [`fused`]: the
//!   custom ops and the functions the layers call.

#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod awake;
pub mod bias;
pub mod composed;
pub mod conv2d;
pub mod conv3d;
#[cfg(target_arch = "x86_64")]
mod direct3d;
mod drivers;
mod elem;
mod flag;
pub mod fused;
pub mod gathered_conv2d;
mod gemm;
mod geom;
mod im2col;
mod implicit;
mod layout;
pub(crate) mod partials;
pub mod winograd;
