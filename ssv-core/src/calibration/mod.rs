//! Viewpoint calibration (paper Sec. 5 "Viewpoint calibration"; docs/method.md, "Evaluation").
//!
//! Self-supervised angles live in V's own frame; a calibration fitted on a few labeled images
//! maps them to a dataset's frame. It is stored in the checkpoint's metadata (`ssv.calibration`)
//! so that a predictor reports calibrated angles. [`fit`] fits one; `ssv-train calibrate` draws
//! the labeled images and predicts V's raw angles on them.

pub mod fit;

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::rotation::{rotation_matrix, viewpoint_from_matrix};
use crate::Viewpoint;

/// `truth_deg = slope * predicted_deg + intercept_deg` for one angle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinearMap {
    pub slope: f64,
    pub intercept_deg: f64,
}

impl LinearMap {
    pub const IDENTITY: Self = Self {
        slope: 1.0,
        intercept_deg: 0.0,
    };

    pub fn apply_deg(&self, predicted_deg: f64) -> f64 {
        self.slope * predicted_deg + self.intercept_deg
    }
}

/// How a calibration maps V's angles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum CalibrationMap {
    /// One line per angle, fitted in degrees (the released evaluation's protocol).
    Linear {
        azimuth: LinearMap,
        elevation: LinearMap,
        tilt: LinearMap,
    },
    /// `R_truth = Q R_predicted`, for full-circle categories where a line breaks at the wrap.
    Rotation { matrix: [[f64; 3]; 3] },
}

/// A calibration and the labeled images it was fitted on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    #[serde(flatten)]
    pub map: CalibrationMap,
    /// Files (relative to the labeled folder) used for the fit, so evaluation can exclude them.
    #[serde(default)]
    pub images: Vec<String>,
}

impl Calibration {
    /// Maps a raw viewpoint to the calibrated frame.
    pub fn apply(&self, raw: &Viewpoint) -> Viewpoint {
        match &self.map {
            CalibrationMap::Linear {
                azimuth,
                elevation,
                tilt,
            } => Viewpoint::from_deg(
                azimuth.apply_deg(raw.azimuth_deg()),
                elevation.apply_deg(raw.elevation_deg()),
                tilt.apply_deg(raw.tilt_deg()),
            ),
            CalibrationMap::Rotation { matrix } => {
                let q = Matrix3::from_fn(|r, c| matrix[r][c]);
                viewpoint_from_matrix(&(q * rotation_matrix(raw)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_map_applies_per_angle_in_degrees() {
        let cal = Calibration {
            map: CalibrationMap::Linear {
                azimuth: LinearMap {
                    slope: 2.0,
                    intercept_deg: 1.0,
                },
                elevation: LinearMap::IDENTITY,
                tilt: LinearMap {
                    slope: -1.0,
                    intercept_deg: 0.0,
                },
            },
            images: vec![],
        };
        let out = cal.apply(&Viewpoint::from_deg(10.0, 20.0, 30.0));
        let [a, e, t] = out.to_deg();
        assert!((a - 21.0).abs() < 1e-9 && (e - 20.0).abs() < 1e-9 && (t + 30.0).abs() < 1e-9);
    }

    #[test]
    fn identity_rotation_calibration_is_a_no_op_and_json_round_trips() {
        let cal = Calibration {
            map: CalibrationMap::Rotation {
                matrix: [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
            },
            images: vec!["a.png".into()],
        };
        let vp = Viewpoint::from_deg(40.0, -15.0, 8.0);
        let out = cal.apply(&vp).to_deg();
        for (x, y) in out.iter().zip(vp.to_deg()) {
            assert!((x - y).abs() < 1e-9, "{out:?} vs {vp:?}");
        }
        let json = serde_json::to_string(&cal).unwrap();
        assert!(json.contains("\"method\":\"rotation\""), "{json}");
        assert_eq!(serde_json::from_str::<Calibration>(&json).unwrap(), cal);
    }
}
