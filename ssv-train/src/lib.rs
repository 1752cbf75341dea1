//! Self-supervised training of SSV (paper Sections 3-4, supplementary B; docs/method.md,
//! "Losses").
//!
//! V and S are trained in alternation from an unlabeled image folder: a V step with S frozen
//! ([`losses`]: `L_dis`, `L_sv`, `L_imc`, `L_sym`) and an S step with V frozen (`L_adv`,
//! `L_sv,pair`, `L_fc`), each with Adam, plus a moving average of S for sampling.
//!
//! With a few labeled images (paper Sec. 5; docs/method.md, "Evaluation"): [`labeled`] reads a
//! labeled folder, [`calibrate`] fits the map from V's frame to the labels' and stores it in the
//! checkpoint, [`eval`] scores calibrated predictions with the paper's [`metrics`], and
//! [`baseline`] is the frozen-feature regressor of the Table 1 comparison. [`refinable`] writes
//! a trained model that `train --init` refines on a new collection.

pub mod augment;
pub mod baseline;
pub mod bench;
pub mod calibrate;
pub mod config;
pub mod critic;
pub mod data;
pub mod error;
pub mod eval;
pub mod kid;
pub mod labeled;
pub mod losses;
pub mod metrics;
pub mod optim;
pub mod perceptual;
pub mod refinable;
pub mod run;
pub mod samples;
pub mod sampling;
pub mod session;
pub mod supervised;
pub mod synth;
pub mod trainer;
pub mod visuals;

pub use config::TrainConfig;
pub use error::TrainError;
pub use trainer::{StepLosses, TrainState, Trainer};
