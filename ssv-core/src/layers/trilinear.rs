//! Trilinear x2 upsampling of 3D volumes (align_corners = false).
// CONTRACT STUB.

use candle_core::{Result, Tensor};

/// (B, C, D, H, W) -> (B, C, 2D, 2H, 2W).
pub fn upsample2x(xs: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = xs.dims5()?;
    let x = xs
        .reshape((b, c * d, h, w))?
        .upsample_nearest2d(2 * h, 2 * w)?;
    let x = x.reshape((b, c, d, 1, 4 * h * w))?;
    Tensor::cat(&[&x, &x], 3)?.reshape((b, c, 2 * d, 2 * h, 2 * w))
}
