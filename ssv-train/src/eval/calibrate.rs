//! Viewpoint calibration (paper Sec. 5 "Viewpoint calibration"; docs/method.md, "Evaluation"): V's
//! self-supervised angles live in its own frame; a map fitted on a few labeled images (the paper:
//! 100) takes them to a dataset's frame, and every reported number is after it.
//!
//! Two fits, both from V's raw viewpoints to the labels:
//! - [`Method::Linear`], the paper's and the released test's protocol: per angle, least squares
//!   `truth_deg = slope * predicted_deg + intercept_deg`, in plain degrees. For faces (BIWI:
//!   azimuth +-80, elevation +-40, tilt +-30) nothing wraps, so nothing is unwrapped: the map
//!   is applied at inference to V's raw angles in (-180, 180], exactly as fitted. When the
//!   predictions (or labels) of an angle do cross +-180 (a frame turned by about 180 degrees, or
//!   a full-circle category) a line breaks there; [`wrap_warnings`] says so.
//! - [`Method::Rotation`]: the best rotation `Q` with `R_truth = Q R_predicted`
//!   ([`best_rotation_alignment`]), fitted on rotation matrices, so it has no wrap-around at all:
//!   the generalisation for full-circle categories (cars, buses, trains).
//!
//! The result is stored in the checkpoint's `ssv.calibration` metadata with the files it was
//! fitted on (`weights-format.md` section 2), so that `ssv-infer` reports calibrated angles and
//! `ssv-train eval` leaves those files out.

use ssv_core::calibration::Calibration;
use ssv_core::{Checkpoint, Viewpoint};
use ssv_infer::Predictor;

use crate::error::{Result, TrainError};
use crate::labeled::{prepared_batches, LabeledFolder, Skipped};
use crate::metrics::{self, EvalReport};

/// The paper's number of calibration images.
pub const DEFAULT_N: usize = 100;

/// Images per forward pass of V.
pub const BATCH_SIZE: usize = 16;

pub use ssv_core::calibration::fit::{
    crosses_wrap, fit, fit_line, fit_linear, fit_rotation, wrap_warnings, FitError, Method,
};

/// How to calibrate.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateOptions {
    /// Labeled images drawn for the fit.
    pub n: usize,
    /// Seed of the draw ([`LabeledFolder::choose`]).
    pub seed: u64,
    pub method: Method,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            n: DEFAULT_N,
            seed: 0,
            method: Method::Linear,
        }
    }
}

/// What [`calibrate`] did.
#[derive(Debug, Clone)]
pub struct CalibrateSummary {
    /// Now also in the checkpoint.
    pub calibration: Calibration,
    /// The calibration's scores on the images it was fitted on (in-sample).
    pub fit: EvalReport,
    /// Drawn images that could not be read; left out of the fit.
    pub skipped: Vec<Skipped>,
    /// The checkpoint held a calibration before, now replaced.
    pub replaced: bool,
    pub warnings: Vec<String>,
}

/// Draws `options.n` images of `folder`, predicts V's raw viewpoints on them, fits the map and
/// sets it as `checkpoint`'s calibration (any earlier one is replaced: the fit is on raw angles).
/// Drawn images that cannot be read are skipped (and not listed in the calibration's images).
pub fn calibrate(
    checkpoint: &mut Checkpoint,
    folder: &LabeledFolder,
    options: &CalibrateOptions,
) -> Result<CalibrateSummary> {
    let chosen = folder.choose(options.n, options.seed)?;
    let predictor = Predictor::from_checkpoint(checkpoint.clone())?;
    let mut used = Vec::with_capacity(chosen.len());
    let mut raw = Vec::with_capacity(chosen.len());
    let mut skipped = Vec::new();
    for batch in prepared_batches(folder, &chosen, predictor.resolution(), BATCH_SIZE) {
        skipped.extend(batch.skipped);
        let predictions = predictor.predict_prepared(&batch.images)?;
        used.extend(batch.indices);
        raw.extend(predictions.iter().map(|p| p.raw));
    }
    let truth: Vec<Viewpoint> = used.iter().map(|&i| folder.images[i].truth).collect();
    let map = fit(options.method, &raw, &truth)?;
    let mut warnings = match options.method {
        Method::Linear => wrap_warnings(&raw, &truth),
        Method::Rotation => Vec::new(),
    };
    let calibration = Calibration {
        map,
        images: used
            .iter()
            .map(|&i| folder.images[i].file.clone())
            .collect(),
    };
    let calibrated: Vec<Viewpoint> = raw.iter().map(|v| calibration.apply(v)).collect();
    let fit = metrics::score(&calibrated, &truth).ok_or_else(|| TrainError::Run {
        path: folder.labels.clone(),
        reason: "no calibration image could be scored".into(),
    })?;
    let replaced = checkpoint.calibration.is_some();
    if replaced {
        warnings.push("the model's earlier calibration is replaced (fitted on raw angles)".into());
    }
    checkpoint.calibration = Some(calibration.clone());
    Ok(CalibrateSummary {
        calibration,
        fit,
        skipped,
        replaced,
        warnings,
    })
}
