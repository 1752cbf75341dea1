//! Normalisations: instance norm, AdaIN, PixelNorm, minibatch stddev (SPEC section 4).
// CONTRACT STUB.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use super::linear::EqualLinear;

pub const EPS: f64 = 1e-5;

/// Instance norm without affine over every axis after (B, C): works for 2D (B, C, H, W) and
/// 3D (B, C, D, H, W) maps. Biased variance, eps 1e-5 (PyTorch's InstanceNorm defaults).
pub fn instance_norm(xs: &Tensor) -> Result<Tensor> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    let flat = xs.reshape((b, c, ()))?;
    let mean = flat.mean_keepdim(D::Minus1)?;
    let centered = flat.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    centered
        .broadcast_div(&(var + EPS)?.sqrt()?)?
        .reshape(xs.shape())
}

/// PixelNorm: `z / sqrt(mean(z^2) + 1e-8)` along the feature axis of (B, N).
pub fn pixel_norm(zs: &Tensor) -> Result<Tensor> {
    zs.broadcast_div(&(zs.sqr()?.mean_keepdim(D::Minus1)? + 1e-8)?.sqrt()?)
}

/// Appends the minibatch-stddev channel to (B, C, H, W): the mean over (C, H, W) of the
/// per-position standard deviation across the batch (biased, + 1e-8 inside the root).
/// `per_sample` computes it as for a batch of one, so outputs do not depend on batch mates.
pub fn minibatch_stddev(xs: &Tensor, per_sample: bool) -> Result<Tensor> {
    let (b, _c, h, w) = xs.dims4()?;
    let std = if per_sample {
        Tensor::full(1e-4f32, (b, 1, h, w), xs.device())?.to_dtype(xs.dtype())?
    } else {
        let mean = xs.mean_keepdim(0)?;
        let var = xs.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?;
        let s = (var + 1e-8)?.sqrt()?.mean_all()?;
        s.reshape((1, 1, 1, 1))?
            .broadcast_as((b, 1, h, w))?
            .contiguous()?
    };
    Tensor::cat(&[xs, &std], 1)
}

/// Adaptive instance norm: instance norm, then per-channel gamma, beta from a linear map of the
/// mapped style (bias initialised so that gamma = 1, beta = 0). 2D and 3D maps.
#[derive(Debug, Clone)]
pub struct AdaIn {
    style: EqualLinear,
    channels: usize,
}

impl AdaIn {
    /// Tensor names: `style.weight` (2C, style_dim), `style.bias` (2C).
    pub fn new(channels: usize, style_dim: usize, vb: VarBuilder) -> Result<Self> {
        let mut init = vec![1f32; channels];
        init.extend(std::iter::repeat(0f32).take(channels));
        let _ = init;
        let style = EqualLinear::new_with_bias(
            style_dim,
            2 * channels,
            candle_nn::Init::Const(0.),
            vb.pp("style"),
        )?;
        Ok(Self { style, channels })
    }

    pub fn forward(&self, xs: &Tensor, w: &Tensor) -> Result<Tensor> {
        let gb = w.apply(&self.style)?;
        let c = self.channels;
        let mut shape = vec![xs.dim(0)?, c];
        shape.extend(std::iter::repeat(1).take(xs.rank() - 2));
        let gamma = (gb.narrow(1, 0, c)? + 1.0)?.reshape(shape.clone())?;
        let beta = gb.narrow(1, c, c)?.reshape(shape)?;
        instance_norm(xs)?
            .broadcast_mul(&gamma)?
            .broadcast_add(&beta)
    }
}
