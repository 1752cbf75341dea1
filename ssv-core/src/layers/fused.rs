//! CONTRACT STUB (owned by the conv worktree).
use candle_core::{Result, Tensor};
pub fn instance_norm_leaky_relu(xs: &Tensor) -> Result<Tensor> {
    super::leaky_relu(&super::norm::instance_norm(xs)?)
}
