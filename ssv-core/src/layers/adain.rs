//! Adaptive instance norm, S's way of putting the style code into every block (docs/method.md,
//! "Networks"; supplementary Table 5).
//!
//! Per-channel scales are folded into one small `(B, C, 1)` factor before touching the full map:
//! every full-size op saved is one pass forward and about two in the backward.

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::linear::EqualLinear;
use crate::kernels::composed::{flatten_spatial, normalize};

/// Adaptive instance norm: instance norm, then per-channel gamma, beta from a linear map of the
/// mapped style (bias initialised so that gamma = 1, beta = 0). 2D and 3D maps.
#[derive(Debug, Clone)]
pub struct AdaIn {
    style: EqualLinear,
    channels: usize,
}

impl AdaIn {
    /// Tensor names: `style.weight` (2C, style_dim), `style.bias` (2C).
    ///
    /// A freshly created `style.bias` is set to `[1; C] ++ [0; C]`, so the layer starts as a
    /// plain instance norm; a bias the builder already holds (a checkpoint, a shared `VarMap`)
    /// is used as stored.
    pub fn new(channels: usize, style_dim: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("style");
        if !vb.contains_tensor("bias") {
            // No `Init` is piecewise constant: create the variable zeroed, then write the gamma
            // half in place (the builder hands out the variable's own storage).
            let bias = vb.get_with_hints(2 * channels, "bias", Init::Const(0.0))?;
            bias.slice_set(&Tensor::ones(channels, bias.dtype(), bias.device())?, 0, 0)?;
        }
        let style = EqualLinear::new_with_bias(style_dim, 2 * channels, Init::Const(0.0), vb)?;
        Ok(Self { style, channels })
    }

    /// `xs` (B, C, ...) 2D or 3D map, `w` (B, style_dim) mapped style.
    pub fn forward(&self, xs: &Tensor, w: &Tensor) -> Result<Tensor> {
        let flat = flatten_spatial(xs, "AdaIN")?;
        let c = self.check(xs, w)?;
        let gamma_beta = self.style.forward(w)?.unsqueeze(2)?;
        let gamma = gamma_beta.narrow(1, 0, c)?;
        // Contiguous, so the full-size broadcast add takes candle's fast path.
        let beta = gamma_beta.narrow(1, c, c)?.contiguous()?;
        normalize(&flat, Some(&gamma), Some(&beta))?.reshape(xs.shape())
    }

    /// `leaky_relu(self.forward(xs, w))`, the pair every AdaIN of S is followed by, as one
    /// fused op with a fused backward on the CPU (see [`crate::kernels::fused`]).
    pub fn forward_leaky_relu(&self, xs: &Tensor, w: &Tensor) -> Result<Tensor> {
        flatten_spatial(xs, "AdaIN")?;
        let c = self.check(xs, w)?;
        let gamma_beta = self.style.forward(w)?;
        let gamma = gamma_beta.narrow(1, 0, c)?;
        let beta = gamma_beta.narrow(1, c, c)?;
        crate::kernels::fused::adain_leaky_relu(xs, &gamma, &beta)
    }

    /// The channel count, after checking `xs` (B, C, ...) and `w` (B, style_dim) agree with it.
    fn check(&self, xs: &Tensor, w: &Tensor) -> Result<usize> {
        let (b, c) = (xs.dim(0)?, xs.dim(1)?);
        if c != self.channels || w.rank() != 2 || w.dim(0)? != b {
            bail!(
                "AdaIN: expected a (B, {}, ...) map and a (B, style_dim) style, got {:?} and {:?}",
                self.channels,
                xs.shape(),
                w.shape()
            )
        }
        Ok(c)
    }
}
