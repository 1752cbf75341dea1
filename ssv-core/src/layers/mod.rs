//! Building blocks that candle does not provide, each differentiable on the CPU.

pub mod activation;
pub mod bias;
pub mod bilinear;
pub mod conv2d;
pub mod conv3d;
#[cfg(target_arch = "x86_64")]
mod direct3d;
pub mod fused;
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
