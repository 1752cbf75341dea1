//! Judging a V and an S with a few labels (paper Sec. 5): labeled folders, calibration, the
//! paper's metrics and the evaluation, the frozen-feature baseline, the supervised upper bound,
//! and the diagnostics of S and of the critic (S's images as a labeled folder, KID, ADA's
//! overfitting heuristics).

pub mod baseline;
pub mod calibrate;
pub mod critic;
mod evaluate;
pub mod kid;
pub mod labeled;
pub mod metrics;
pub mod samples;
pub mod supervised;

pub use evaluate::{evaluate, evaluation_indices, EvalOutcome};
