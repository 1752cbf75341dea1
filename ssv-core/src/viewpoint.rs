//! The viewpoint and its encoding (paper Sec. 3, SPEC section 2).
// CONTRACT STUB.

use serde::{Deserialize, Serialize};

/// Three Euler angles in radians; see [`crate::rotation`] for the convention.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Viewpoint {
    pub azimuth: f64,
    pub elevation: f64,
    pub tilt: f64,
}
