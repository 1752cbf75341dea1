//! Bilinear x2 upsampling and x0.5 downsampling of 2D maps (align_corners = false).
// CONTRACT STUB.

use candle_core::{Result, Tensor};

/// (B, C, H, W) -> (B, C, 2H, 2W), PyTorch `interpolate(scale_factor=2, mode="bilinear")`.
pub fn upsample2x(xs: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = xs.dims4()?;
    xs.upsample_nearest2d(2 * h, 2 * w)
}

/// (B, C, H, W) -> (B, C, H/2, W/2); bilinear x0.5 with align_corners = false is 2x2 average pooling.
pub fn downsample2x(xs: &Tensor) -> Result<Tensor> {
    xs.avg_pool2d(2)
}
