//! The library's error type.

use std::path::PathBuf;

use ssv_core::CheckpointError;

use crate::data::DataError;
use crate::labeled::LabelsError;
use crate::perceptual::PerceptualError;
use crate::visuals::VisualsError;
use ssv_core::calibration::fit::FitError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("loss {term} is {value} at step {step}; stopping (the last checkpoint written before it is kept)")]
    NonFinite { term: String, value: f64, step: u64 },
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Checkpoint(#[from] Box<CheckpointError>),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Visuals(#[from] VisualsError),
    #[error(transparent)]
    Perceptual(#[from] PerceptualError),
    #[error("{path}: cannot read or write")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Run { path: PathBuf, reason: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Infer(#[from] ssv_infer::InferError),
    #[error(transparent)]
    Labels(#[from] LabelsError),
    #[error("the calibration cannot be fitted")]
    Fit(#[from] FitError),
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;

impl From<CheckpointError> for TrainError {
    fn from(e: CheckpointError) -> Self {
        // Boxed: the report inside a checkpoint error would make every `Result` large.
        Self::Checkpoint(Box::new(e))
    }
}
