//! Activations used by both networks.

use candle_core::{Result, Tensor};

/// Leaky ReLU with slope 0.2 (supplementary Tables 4-5), as `max(x, 0.2 x)`.
///
/// Two tensor ops instead of candle-nn's five, which halves the activation memory kept for
/// backward and stays correct under double backward.
pub fn leaky_relu(xs: &Tensor) -> Result<Tensor> {
    xs.maximum(&(xs * 0.2)?)
}
