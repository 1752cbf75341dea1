//! Differentiable rigid rotation of a feature volume (SPEC section 3).
// CONTRACT STUB.

use candle_core::{Result, Tensor};

/// Rotates `volume` (B, C, D, H, W) by `rotation` (B, 3, 3): every output voxel at normalized
/// (x, y, z) samples the input at `R (x, y, z)` trilinearly with zeros outside (PyTorch
/// `affine_grid` + `grid_sample`, align_corners = false). Differentiable w.r.t. both inputs.
pub fn rotate_volume(volume: &Tensor, rotation: &Tensor) -> Result<Tensor> {
    let _ = rotation;
    Ok(volume.clone())
}
