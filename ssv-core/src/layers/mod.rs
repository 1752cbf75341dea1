//! The blocks the networks are built of (docs/method.md, "Networks"): the equalized-learning-rate
//! convolutions and linear map, AdaIN, the normalisations, resampling and the volume rotation.
//! Their arithmetic on the CPU is in [`crate::kernels`].

pub mod adain;
pub mod bilinear;
pub mod conv2d;
pub mod conv3d;
pub mod linear;
pub mod norm;
pub mod rotate;
pub mod shading;
pub mod trilinear;

/// Leaky ReLU with slope 0.2, the activation of both networks (defined in
/// [`crate::kernels::composed`], beside the fused kernels that apply it).
pub use crate::kernels::composed::leaky_relu;
pub use adain::AdaIn;
pub use conv2d::{EqualConv2d, FoldedConv2d};
pub use conv3d::EqualConv3d;
pub use linear::EqualLinear;

use candle_core::{Module, Result, Tensor};

/// A convolution layer whose output goes straight into an instance norm (plain or adaptive).
/// The norm subtracts every per-channel constant, so the layer's bias cancels exactly: adding
/// it would cost a pass over the map and its gradient (exactly zero, so only rounding noise,
/// which Adam's normalisation would turn into full-size random steps) another.
pub trait ConvBeforeNorm: Module {
    /// The convolution without its bias; the same normalized output as [`Module::forward`].
    fn forward_before_norm(&self, xs: &Tensor) -> Result<Tensor>;
}
