//! Rotation matrices from viewpoints and the geodesic distance (SPEC section 3).
// CONTRACT STUB.
// temporary until the rotation worktree lands
use crate::Viewpoint;
pub fn rotation_matrix(_: &Viewpoint) -> nalgebra::Matrix3<f64> {
    unimplemented!()
}
pub fn viewpoint_from_matrix(_: &nalgebra::Matrix3<f64>) -> Viewpoint {
    unimplemented!()
}
pub fn rotation_matrices(_: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    unimplemented!()
}
