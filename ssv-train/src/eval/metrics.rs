//! The evaluation metrics of the paper (Sec. 5; docs/method.md, "Evaluation"): per-angle mean
//! absolute error and its mean over the angles (faces, BIWI), the median geodesic error and
//! Acc@pi/6 (objects, Pascal3D+). All in degrees.

use serde::{Deserialize, Serialize};
use ssv_core::rotation::geodesic_distance_viewpoints;
use ssv_core::Viewpoint;

/// Acc@pi/6: the share of images whose geodesic error is below this.
pub const ACC_THRESHOLD_DEG: f64 = 30.0;

/// Mean absolute errors per angle, and their mean.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaeDeg {
    pub azimuth: f64,
    pub elevation: f64,
    pub tilt: f64,
    pub mean: f64,
}

/// The scores of predicted viewpoints against the truth. Serialises to the one-line JSON of
/// `ssv-train eval --json` and `ssv-train baseline --json`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Images scored.
    pub n: usize,
    pub mae_deg: MaeDeg,
    pub median_geodesic_deg: f64,
    /// Share (0 to 1) of images with a geodesic error under 30 degrees.
    pub acc_pi_6: f64,
}

/// `|a - b|` in degrees on the circle, in `[0, 180]`: 179 and -179 are 2 apart.
pub fn angle_error_deg(a_deg: f64, b_deg: f64) -> f64 {
    let d = (a_deg - b_deg).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// The geodesic distance (docs/method.md, "Angles and rotations") between two viewpoints, in
/// degrees.
pub fn geodesic_error_deg(predicted: &Viewpoint, truth: &Viewpoint) -> f64 {
    geodesic_distance_viewpoints(predicted, truth).to_degrees()
}

/// The median; for an even count the mean of the two middle values. `None` when empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some(0.5 * (sorted[n / 2 - 1] + sorted[n / 2])),
    }
}

/// Scores `predicted[i]` against `truth[i]`; `None` when there is nothing to score or the
/// slices differ in length.
pub fn score(predicted: &[Viewpoint], truth: &[Viewpoint]) -> Option<EvalReport> {
    let n = predicted.len();
    if n == 0 || truth.len() != n {
        return None;
    }
    let mut sums = [0.0; 3];
    let mut geodesic = Vec::with_capacity(n);
    for (p, t) in predicted.iter().zip(truth) {
        for (sum, (a, b)) in sums.iter_mut().zip(p.to_deg().into_iter().zip(t.to_deg())) {
            *sum += angle_error_deg(a, b);
        }
        geodesic.push(geodesic_error_deg(p, t));
    }
    let [azimuth, elevation, tilt] = sums.map(|s| s / n as f64);
    let accurate = geodesic.iter().filter(|&&g| g < ACC_THRESHOLD_DEG).count();
    Some(EvalReport {
        n,
        mae_deg: MaeDeg {
            azimuth,
            elevation,
            tilt,
            mean: (azimuth + elevation + tilt) / 3.0,
        },
        median_geodesic_deg: median(&geodesic)?,
        acc_pi_6: accurate as f64 / n as f64,
    })
}

impl EvalReport {
    /// The human-readable table of `ssv-train eval` and `baseline`.
    pub fn table(&self) -> String {
        let m = &self.mae_deg;
        format!(
            "{:<24}{:>10}\n{:<24}{:>10.2}\n{:<24}{:>10.2}\n{:<24}{:>10.2}\n{:<24}{:>10.2}\n\
             {:<24}{:>10.2}\n{:<24}{:>10.3}\n{:<24}{:>10}\n",
            "metric",
            "value",
            "MAE azimuth (deg)",
            m.azimuth,
            "MAE elevation (deg)",
            m.elevation,
            "MAE tilt (deg)",
            m.tilt,
            "MAE mean (deg)",
            m.mean,
            "median geodesic (deg)",
            self.median_geodesic_deg,
            "Acc@pi/6",
            self.acc_pi_6,
            "images",
            self.n,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_error_wraps_to_the_short_way_round() {
        let cases = [
            (179.0, -179.0, 2.0),
            (-179.0, 179.0, 2.0),
            (10.0, 350.0, 20.0),
            (0.0, 180.0, 180.0),
            (90.0, -90.0, 180.0),
            (30.0, 20.0, 10.0),
            (20.0, 30.0, 10.0),
            (725.0, 0.0, 5.0),
            (-5.0, -5.0, 0.0),
        ];
        for (a, b, want) in cases {
            let got = angle_error_deg(a, b);
            assert!((got - want).abs() < 1e-12, "{a} vs {b}: {got}, want {want}");
        }
    }

    #[test]
    fn geodesic_error_is_in_degrees_and_wraps() {
        // Azimuth alone: the rotation angle is the azimuth difference, across the wrap too.
        let g = geodesic_error_deg(
            &Viewpoint::from_deg(179.0, 0.0, 0.0),
            &Viewpoint::from_deg(-179.0, 0.0, 0.0),
        );
        assert!((g - 2.0).abs() < 1e-9, "{g}");
        let g = geodesic_error_deg(
            &Viewpoint::from_deg(0.0, 0.0, 25.0),
            &Viewpoint::from_deg(0.0, 0.0, -20.0),
        );
        assert!((g - 45.0).abs() < 1e-9, "{g}");
        // Two viewpoints of one rotation (e -> 180 - e with a, t turned by 180) are 0 apart.
        let g = geodesic_error_deg(
            &Viewpoint::from_deg(30.0, 20.0, 10.0),
            &Viewpoint::from_deg(-150.0, 160.0, -170.0),
        );
        assert!(g.abs() < 1e-6, "{g}");
    }

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[7.0]), Some(7.0));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn scores_of_a_hand_case() {
        // Errors by hand: image 1 is off by 10 deg in azimuth only (geodesic 10), image 2 by
        // 40 deg in tilt only (geodesic 40), image 3 by 2 deg in azimuth across the wrap
        // (geodesic 2), image 4 by 20 deg in elevation only (geodesic 20).
        let truth = [
            Viewpoint::from_deg(0.0, 0.0, 0.0),
            Viewpoint::from_deg(10.0, 5.0, 0.0),
            Viewpoint::from_deg(-179.0, 0.0, 0.0),
            Viewpoint::from_deg(0.0, -10.0, 0.0),
        ];
        let predicted = [
            Viewpoint::from_deg(10.0, 0.0, 0.0),
            Viewpoint::from_deg(10.0, 5.0, 40.0),
            Viewpoint::from_deg(179.0, 0.0, 0.0),
            Viewpoint::from_deg(0.0, 10.0, 0.0),
        ];
        let r = score(&predicted, &truth).unwrap();
        assert_eq!(r.n, 4);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(close(r.mae_deg.azimuth, 3.0), "{r:?}"); // (10 + 0 + 2 + 0) / 4
        assert!(close(r.mae_deg.elevation, 5.0), "{r:?}"); // (0 + 0 + 0 + 20) / 4
        assert!(close(r.mae_deg.tilt, 10.0), "{r:?}"); // (0 + 40 + 0 + 0) / 4
        assert!(close(r.mae_deg.mean, 6.0), "{r:?}");
        assert!(close(r.median_geodesic_deg, 15.0), "{r:?}"); // of 2, 10, 20, 40
        assert!(close(r.acc_pi_6, 0.75), "{r:?}"); // 40 is not under 30
                                                   // Acc@pi/6 counts errors under 30 degrees.
        for (deg, want) in [(29.0, 1.0), (31.0, 0.0)] {
            let r = score(
                &[Viewpoint::from_deg(deg, 0.0, 0.0)],
                &[Viewpoint::default()],
            );
            assert_eq!(r.unwrap().acc_pi_6, want, "{deg}");
        }
        assert_eq!(score(&[], &[]), None);
        assert_eq!(score(&predicted[..1], &truth), None);
    }

    #[test]
    fn json_has_the_documented_shape() {
        let r = score(&[Viewpoint::default()], &[Viewpoint::default()]).unwrap();
        let v: serde_json::Value = serde_json::to_value(r).unwrap();
        let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        assert_eq!(keys.len(), 4);
        for key in ["n", "mae_deg", "median_geodesic_deg", "acc_pi_6"] {
            assert!(v.get(key).is_some(), "{key}");
        }
        for key in ["azimuth", "elevation", "tilt", "mean"] {
            assert!(v["mae_deg"][key].is_number(), "{key}");
        }
        assert_eq!(v["mae_deg"].as_object().unwrap().len(), 4);
    }
}
