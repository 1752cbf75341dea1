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

use candle_core::Tensor;

/// One angle's head outputs.
#[derive(Debug, Clone)]
pub struct AngleHead {
    /// (B, 2) log-softmax: (log cos^2, log sin^2).
    pub log_ccss: Tensor,
    /// (B, 4) sign-class logits.
    pub sign_logits: Tensor,
}

/// The three angle heads of V.
#[derive(Debug, Clone)]
pub struct ViewpointHeads {
    pub azimuth: AngleHead,
    pub elevation: AngleHead,
    pub tilt: AngleHead,
}
impl Viewpoint {
    pub fn from_deg(a: f64, e: f64, t: f64) -> Self {
        Self {
            azimuth: a.to_radians(),
            elevation: e.to_radians(),
            tilt: t.to_radians(),
        }
    }
    pub fn azimuth_deg(&self) -> f64 {
        self.azimuth.to_degrees()
    }
    pub fn elevation_deg(&self) -> f64 {
        self.elevation.to_degrees()
    }
    pub fn tilt_deg(&self) -> f64 {
        self.tilt.to_degrees()
    }
    pub fn to_deg(&self) -> [f64; 3] {
        [self.azimuth_deg(), self.elevation_deg(), self.tilt_deg()]
    }
}
