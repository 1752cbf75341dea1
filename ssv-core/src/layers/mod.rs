//! Building blocks that candle does not provide, each differentiable on the CPU.

pub mod activation;
pub mod bias;
pub mod bilinear;
pub mod conv2d;
pub mod conv3d;
#[cfg(target_arch = "x86_64")]
mod direct3d;
pub mod fused;
#[cfg(target_arch = "x86_64")]
mod gather_gemm;
pub mod linear;
pub mod norm;
pub mod rotate;
pub mod trilinear;
pub mod winograd;

pub use activation::leaky_relu;
pub use conv2d::EqualConv2d;
pub use conv3d::EqualConv3d;
pub use linear::EqualLinear;
pub use norm::AdaIn;

use candle_core::{Module, Result, Tensor};

/// A convolution layer whose output goes straight into an instance norm (plain or adaptive).
/// The norm subtracts every per-channel constant, so the layer's bias cancels exactly: adding
/// it would cost a pass over the map and its gradient (exactly zero, so only rounding noise,
/// which Adam's normalisation would turn into full-size random steps) another.
pub trait ConvBeforeNorm: Module {
    /// The convolution without its bias; the same normalized output as [`Module::forward`].
    fn forward_before_norm(&self, xs: &Tensor) -> Result<Tensor>;
}
