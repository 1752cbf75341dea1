//! Evaluation on a labeled folder (paper Sec. 5; docs/method.md, "Evaluation"): the calibrated
//! viewpoints of every labeled image the calibration was not fitted on, scored with
//! [`crate::metrics`].

use std::collections::HashSet;

use ssv_core::{Calibration, Viewpoint};
use ssv_infer::Predictor;

use crate::error::{Result, TrainError};
use crate::labeled::{normalise_name, prepared_batches, LabeledFolder, Skipped};
use crate::metrics::{self, EvalReport};

/// What [`evaluate`] measured and left out.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    pub report: EvalReport,
    /// Labeled images left out because the calibration was fitted on them.
    pub excluded: usize,
    /// Images that could not be read (warned about, not scored).
    pub skipped: Vec<Skipped>,
    /// Whether the scored angles are calibrated (else raw, in V's own frame).
    pub calibrated: bool,
    pub warnings: Vec<String>,
}

/// Indices of `folder`'s images that are not among `calibration`'s images (by normalised
/// name), and how many were excluded.
pub fn evaluation_indices(
    folder: &LabeledFolder,
    calibration: Option<&Calibration>,
) -> (Vec<usize>, usize) {
    let fitted: HashSet<String> = calibration
        .map(|c| c.images.iter().filter_map(|f| normalise_name(f)).collect())
        .unwrap_or_default();
    let kept: Vec<usize> = (0..folder.len())
        .filter(|&i| !fitted.contains(&folder.images[i].file))
        .collect();
    let excluded = folder.len() - kept.len();
    (kept, excluded)
}

/// Predicts the viewpoint of every labeled image not used by the predictor's calibration
/// (calibrated when it has one, else raw with a warning) and scores it against the labels.
pub fn evaluate(
    predictor: &Predictor,
    folder: &LabeledFolder,
    batch_size: usize,
) -> Result<EvalOutcome> {
    let calibration = predictor.calibration();
    let mut warnings = Vec::new();
    if calibration.is_none() {
        warnings.push(
            "the model has no calibration: scoring V's raw angles, which live in its own frame \
             (fit one with `ssv-train calibrate`)"
                .to_string(),
        );
    }
    let (indices, excluded) = evaluation_indices(folder, calibration);
    if let Some(c) = calibration {
        if !c.images.is_empty() && excluded < c.images.len() {
            warnings.push(format!(
                "{} of the calibration's {} images are not in {}: fitted on another folder? \
                 (only those listed there are left out)",
                c.images.len() - excluded,
                c.images.len(),
                folder.labels.display()
            ));
        }
    }
    if indices.is_empty() {
        return Err(TrainError::Run {
            path: folder.labels.clone(),
            reason: format!(
                "no image left to evaluate: all {} are calibration images",
                folder.len()
            ),
        });
    }
    let (predicted, truth, skipped) = predict(predictor, folder, &indices, batch_size)?;
    let report = metrics::score(&predicted, &truth).ok_or_else(|| TrainError::Run {
        path: folder.labels.clone(),
        reason: format!(
            "none of the {} images to evaluate could be read",
            indices.len()
        ),
    })?;
    Ok(EvalOutcome {
        report,
        excluded,
        skipped,
        calibrated: calibration.is_some(),
        warnings,
    })
}

/// `(predicted, truth, skipped)` over `indices`; predictions are calibrated when the predictor
/// has a calibration.
fn predict(
    predictor: &Predictor,
    folder: &LabeledFolder,
    indices: &[usize],
    batch_size: usize,
) -> Result<(Vec<Viewpoint>, Vec<Viewpoint>, Vec<Skipped>)> {
    let (mut predicted, mut truth, mut skipped) = (Vec::new(), Vec::new(), Vec::new());
    for batch in prepared_batches(folder, indices, predictor.resolution(), batch_size) {
        skipped.extend(batch.skipped);
        let predictions = predictor.predict_prepared(&batch.images)?;
        predicted.extend(predictions.iter().map(|p| p.viewpoint()));
        truth.extend(batch.indices.iter().map(|&i| folder.images[i].truth));
    }
    Ok((predicted, truth, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labeled::LabeledImage;
    use ssv_core::calibration::{CalibrationMap, LinearMap};

    fn folder(files: &[&str]) -> LabeledFolder {
        LabeledFolder {
            dir: "d".into(),
            labels: "d/labels.csv".into(),
            images: files
                .iter()
                .enumerate()
                .map(|(k, f)| LabeledImage {
                    file: f.to_string(),
                    path: format!("d/{f}").into(),
                    truth: Viewpoint::default(),
                    line: k as u64 + 2,
                })
                .collect(),
        }
    }

    fn calibration(images: &[&str]) -> Calibration {
        Calibration {
            map: CalibrationMap::Linear {
                azimuth: LinearMap::IDENTITY,
                elevation: LinearMap::IDENTITY,
                tilt: LinearMap::IDENTITY,
            },
            images: images.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn calibration_images_are_excluded_by_normalised_name() {
        let f = folder(&["a.png", "sub/b.png", "c.png", "d.png"]);
        let cal = calibration(&["./sub/b.png", "d.png", "elsewhere.png"]);
        assert_eq!(evaluation_indices(&f, Some(&cal)), (vec![0, 2], 2));
        assert_eq!(evaluation_indices(&f, None), (vec![0, 1, 2, 3], 0));
        assert_eq!(
            evaluation_indices(&f, Some(&calibration(&[]))),
            (vec![0, 1, 2, 3], 0)
        );
    }
}
