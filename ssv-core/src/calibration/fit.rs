//! Fitting a calibration (paper Sec. 5 "Viewpoint calibration"): from V's raw viewpoints on a
//! few labeled images to the labels, either a line per angle in degrees ([`Method::Linear`], the
//! paper's protocol) or one rotation of the whole frame ([`Method::Rotation`], which has no
//! wrap-around, for full-circle categories).

use serde::{Deserialize, Serialize};

use super::{CalibrationMap, LinearMap};
use crate::rotation::{best_rotation_alignment, rotation_matrix};
use crate::viewpoint::Angle;
use crate::Viewpoint;

/// Which map to fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Per angle, `truth_deg = slope * predicted_deg + intercept_deg` (the paper's protocol).
    #[default]
    Linear,
    /// `R_truth = Q R_predicted`, the best rotation (for full-circle categories).
    Rotation,
}

impl Method {
    pub const ALL: [Method; 2] = [Method::Linear, Method::Rotation];

    /// The name on the command line and in the checkpoint's metadata.
    pub const fn name(self) -> &'static str {
        match self {
            Method::Linear => "linear",
            Method::Rotation => "rotation",
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown calibration method {s:?}: linear or rotation"))
    }
}

/// Why a calibration cannot be fitted.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("a {} calibration needs at least {needed} readable images, got {got}", method.name())]
    TooFew {
        method: Method,
        needed: usize,
        got: usize,
    },
    #[error("predicted {angle} is the same on all {n} calibration images, so no line can be fitted (an untrained or collapsed V?)")]
    Constant { angle: &'static str, n: usize },
    #[error("the fitted calibration is not finite (non-finite predictions or labels)")]
    NonFinite,
}

/// Least squares `truth = slope * predicted + intercept` (centred sums); `None` when the
/// predictions are constant (the slope is undetermined) or the result is not finite.
pub fn fit_line(predicted_deg: &[f64], truth_deg: &[f64]) -> Option<LinearMap> {
    let n = predicted_deg.len().min(truth_deg.len());
    if n < 2 {
        return None;
    }
    let (p, t) = (&predicted_deg[..n], &truth_deg[..n]);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n as f64;
    let (p_mean, t_mean) = (mean(p), mean(t));
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (x, y) in p.iter().zip(t) {
        sxx += (x - p_mean) * (x - p_mean);
        sxy += (x - p_mean) * (y - t_mean);
    }
    // Constant up to rounding: a spread under 1e-9 of the values' size.
    let tiny = 1e-9 * (1.0 + p_mean.abs());
    if sxx.is_nan() || sxx / n as f64 <= tiny * tiny {
        return None;
    }
    let slope = sxy / sxx;
    let map = LinearMap {
        slope,
        intercept_deg: t_mean - slope * p_mean,
    };
    (map.slope.is_finite() && map.intercept_deg.is_finite()).then_some(map)
}

/// One line per angle from raw viewpoints to the truth (in degrees).
pub fn fit_linear(
    predicted: &[Viewpoint],
    truth: &[Viewpoint],
) -> Result<CalibrationMap, FitError> {
    let n = predicted.len().min(truth.len());
    if n < 2 {
        return Err(FitError::TooFew {
            method: Method::Linear,
            needed: 2,
            got: n,
        });
    }
    let line = |angle: Angle| {
        let degrees = |v: &[Viewpoint]| -> Vec<f64> {
            v[..n].iter().map(|v| v.get(angle).to_degrees()).collect()
        };
        fit_line(&degrees(predicted), &degrees(truth)).ok_or_else(|| {
            let all_finite = predicted[..n]
                .iter()
                .chain(&truth[..n])
                .all(|v| v.get(angle).is_finite());
            match all_finite {
                true => FitError::Constant {
                    angle: angle.name(),
                    n,
                },
                false => FitError::NonFinite,
            }
        })
    };
    Ok(CalibrationMap::Linear {
        azimuth: line(Angle::Azimuth)?,
        elevation: line(Angle::Elevation)?,
        tilt: line(Angle::Tilt)?,
    })
}

/// The rotation `Q` minimising `sum ||Q R(predicted_i) - R(truth_i)||_F^2`.
pub fn fit_rotation(
    predicted: &[Viewpoint],
    truth: &[Viewpoint],
) -> Result<CalibrationMap, FitError> {
    let n = predicted.len().min(truth.len());
    if n == 0 {
        return Err(FitError::TooFew {
            method: Method::Rotation,
            needed: 1,
            got: 0,
        });
    }
    let matrices = |v: &[Viewpoint]| v[..n].iter().map(rotation_matrix).collect::<Vec<_>>();
    let q = best_rotation_alignment(&matrices(predicted), &matrices(truth));
    if !q.iter().all(|x| x.is_finite()) {
        return Err(FitError::NonFinite);
    }
    Ok(CalibrationMap::Rotation {
        matrix: std::array::from_fn(|r| std::array::from_fn(|c| q[(r, c)])),
    })
}

pub fn fit(
    method: Method,
    predicted: &[Viewpoint],
    truth: &[Viewpoint],
) -> Result<CalibrationMap, FitError> {
    match method {
        Method::Linear => fit_linear(predicted, truth),
        Method::Rotation => fit_rotation(predicted, truth),
    }
}

/// Whether angles (degrees) straddle the +-180 cut: the widest gap between neighbours on the
/// circle is not the one across +-180, so the smallest arc holding them all contains it.
pub fn crosses_wrap(values_deg: &[f64]) -> bool {
    let mut v: Vec<f64> = values_deg
        .iter()
        .filter(|x| x.is_finite())
        .map(|x| {
            let w = x.rem_euclid(360.0);
            if w > 180.0 {
                w - 360.0
            } else {
                w
            }
        })
        .collect();
    if v.len() < 2 {
        return false;
    }
    v.sort_by(f64::total_cmp);
    let across = v[0] + 360.0 - v[v.len() - 1];
    v.windows(2).any(|w| w[1] - w[0] > across)
}

/// Warnings for a linear fit whose predictions or labels cross +-180 in some angle.
pub fn wrap_warnings(predicted: &[Viewpoint], truth: &[Viewpoint]) -> Vec<String> {
    let mut warnings = Vec::new();
    for angle in Angle::ALL {
        for (whose, set) in [("V's predicted", predicted), ("the labels'", truth)] {
            let degrees: Vec<f64> = set.iter().map(|v| v.get(angle).to_degrees()).collect();
            if crosses_wrap(&degrees) {
                warnings.push(format!(
                    "{whose} {} crosses +-180 deg on the calibration images: a line per angle \
                     breaks at the wrap-around (--method rotation has none)",
                    angle.name()
                ));
            }
        }
    }
    warnings
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{geodesic_distance_viewpoints, viewpoint_from_matrix};
    use crate::Calibration;
    use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    #[test]
    fn line_of_a_hand_case() {
        // p mean 1.5, t mean 2.75, Sxy 5.5, Sxx 5: slope 1.1, intercept 2.75 - 1.65 = 1.1.
        let map = fit_line(&[0.0, 1.0, 2.0, 3.0], &[1.0, 3.0, 2.0, 5.0]).unwrap();
        assert!(close(map.slope, 1.1, 1e-14) && close(map.intercept_deg, 1.1, 1e-14));
    }

    #[test]
    fn noiseless_lines_are_recovered_exactly() {
        let predicted = [-40.0, -12.5, 0.0, 3.0, 17.25, 60.0];
        for (slope, intercept) in [(2.5, -7.0), (-0.8, 30.0), (1.0, 0.0)] {
            let truth: Vec<f64> = predicted.iter().map(|p| slope * p + intercept).collect();
            let map = fit_line(&predicted, &truth).unwrap();
            assert!(close(map.slope, slope, 1e-13), "{map:?}");
            assert!(close(map.intercept_deg, intercept, 1e-12), "{map:?}");
        }
    }

    #[test]
    fn constant_predictions_are_refused() {
        assert_eq!(fit_line(&[3.0, 3.0, 3.0], &[1.0, 2.0, 3.0]), None);
        assert_eq!(fit_line(&[3.0], &[1.0]), None);
        let vps = [
            Viewpoint::from_deg(10.0, 1.0, 2.0),
            Viewpoint::from_deg(10.0, 5.0, 9.0),
        ];
        let err = fit_linear(&vps, &vps).unwrap_err().to_string();
        assert!(
            err.contains("predicted azimuth is the same on all 2"),
            "{err}"
        );
        let err = fit_linear(&vps[..1], &vps[..1]).unwrap_err().to_string();
        assert!(err.contains("at least 2"), "{err}");
    }

    #[test]
    fn linear_calibration_maps_each_angle() {
        let predicted: Vec<Viewpoint> = (0..7)
            .map(|k| {
                let k = k as f64;
                Viewpoint::from_deg(-30.0 + 9.0 * k, 20.0 - 5.0 * k, -10.0 + 3.0 * k * k)
            })
            .collect();
        let truth: Vec<Viewpoint> = predicted
            .iter()
            .map(|v| {
                let [a, e, t] = v.to_deg();
                Viewpoint::from_deg(-1.5 * a + 4.0, 0.5 * e - 2.0, t + 10.0)
            })
            .collect();
        let map = fit_linear(&predicted, &truth).unwrap();
        let CalibrationMap::Linear {
            azimuth,
            elevation,
            tilt,
        } = map.clone()
        else {
            panic!("{map:?}")
        };
        assert!(close(azimuth.slope, -1.5, 1e-12) && close(azimuth.intercept_deg, 4.0, 1e-12));
        assert!(close(elevation.slope, 0.5, 1e-12) && close(elevation.intercept_deg, -2.0, 1e-12));
        assert!(close(tilt.slope, 1.0, 1e-12) && close(tilt.intercept_deg, 10.0, 1e-12));
        let cal = Calibration {
            map,
            images: vec![],
        };
        for (p, t) in predicted.iter().zip(&truth) {
            let got = cal.apply(p).to_deg();
            assert!(got.iter().zip(t.to_deg()).all(|(g, w)| close(*g, w, 1e-12)));
        }
    }

    #[test]
    fn rotation_alignment_recovers_a_known_q() {
        let axis = Unit::new_normalize(Vector3::new(0.3, -1.0, 0.5));
        let q: Matrix3<f64> = *Rotation3::from_axis_angle(&axis, 2.2).matrix();
        let predicted: Vec<Viewpoint> = (0..12)
            .map(|k| {
                let k = k as f64;
                Viewpoint::from_deg(-170.0 + 29.0 * k, -60.0 + 10.0 * k, 80.0 - 13.0 * k)
            })
            .collect();
        let truth: Vec<Viewpoint> = predicted
            .iter()
            .map(|v| viewpoint_from_matrix(&(q * rotation_matrix(v))))
            .collect();
        let CalibrationMap::Rotation { matrix } = fit_rotation(&predicted, &truth).unwrap() else {
            panic!("not a rotation")
        };
        for r in 0..3 {
            for c in 0..3 {
                assert!(
                    (matrix[r][c] - q[(r, c)]).abs() < 1e-12,
                    "{matrix:?} vs {q}"
                );
            }
        }
        let cal = Calibration {
            map: CalibrationMap::Rotation { matrix },
            images: vec![],
        };
        for (p, t) in predicted.iter().zip(&truth) {
            assert!(geodesic_distance_viewpoints(&cal.apply(p), t).to_degrees() < 1e-9);
        }
        assert!(matches!(
            fit_rotation(&[], &[]),
            Err(FitError::TooFew { needed: 1, .. })
        ));
    }

    #[test]
    fn wrap_crossing_is_detected() {
        assert!(!crosses_wrap(&[-80.0, -10.0, 5.0, 79.0]));
        assert!(crosses_wrap(&[170.0, 178.0, -179.0, -165.0]));
        assert!(crosses_wrap(&[175.0, 185.0]));
        assert!(!crosses_wrap(&[150.0, 170.0, 179.0]));
        assert!(!crosses_wrap(&[10.0]));
        let on_both_sides = [
            Viewpoint::from_deg(179.0, 0.0, 0.0),
            Viewpoint::from_deg(-178.0, 1.0, 0.0),
            Viewpoint::from_deg(175.0, 2.0, 0.0),
        ];
        let w = wrap_warnings(&on_both_sides, &on_both_sides);
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(w[0].contains("V's predicted azimuth crosses"), "{w:?}");
    }
}
