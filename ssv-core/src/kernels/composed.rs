//! The composed forms of the ops the fused kernels speed up: leaky ReLU and instance norm as
//! differentiable candle ops. They define what the fused kernels compute, are the fallback off
//! the CPU, and are what the kernels are tested against.

use candle_core::{bail, Result, Tensor, D};

/// The instance norm's epsilon, inside the root (PyTorch's InstanceNorm default).
pub const EPS: f64 = 1e-5;

/// The negative slope of both networks' leaky ReLUs (supplementary Tables 4-5).
pub const LEAKY_SLOPE: f64 = 0.2;

/// Leaky ReLU with slope [`LEAKY_SLOPE`], as `max(x, 0.2 x)`.
///
/// Two tensor ops instead of candle-nn's five, which halves the activation memory kept for
/// backward and stays correct under double backward.
pub fn leaky_relu(xs: &Tensor) -> Result<Tensor> {
    xs.maximum(&(xs * LEAKY_SLOPE)?)
}

/// `xs` as (B, C, N) with N the flattened spatial axes, after checking there are some.
pub(crate) fn flatten_spatial(xs: &Tensor, op: &str) -> Result<Tensor> {
    if xs.rank() < 3 || xs.dims()[2..].iter().product::<usize>() == 0 {
        bail!(
            "{op}: expected a non-empty (B, C, ...) map, got {:?}",
            xs.shape()
        )
    }
    xs.reshape((xs.dim(0)?, xs.dim(1)?, ()))
}

/// `(x - mean) * scale / std + shift` per (sample, channel) of a (B, C, N) map; `scale` and
/// `shift` are (B, C, 1) or absent.
pub(crate) fn normalize(
    flat: &Tensor,
    scale: Option<&Tensor>,
    shift: Option<&Tensor>,
) -> Result<Tensor> {
    let centered = flat.broadcast_sub(&flat.mean_keepdim(D::Minus1)?)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    let mut factor = (var + EPS)?.sqrt()?.recip()?;
    if let Some(scale) = scale {
        factor = factor.mul(scale)?;
    }
    let out = centered.broadcast_mul(&factor)?;
    match shift {
        Some(shift) => out.broadcast_add(shift),
        None => Ok(out),
    }
}

/// Instance norm without affine over every axis after (B, C): works for 2D (B, C, H, W) and
/// 3D (B, C, D, H, W) maps. Biased variance, eps 1e-5 (PyTorch's InstanceNorm defaults).
pub fn instance_norm(xs: &Tensor) -> Result<Tensor> {
    normalize(&flatten_spatial(xs, "instance norm")?, None, None)?.reshape(xs.shape())
}
