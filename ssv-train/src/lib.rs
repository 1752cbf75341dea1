//! Self-supervised training of SSV (paper Sections 3-4, supplementary B; docs/method.md,
//! "Losses").
//!
//! V and S are trained in alternation from an unlabeled image folder: a V step with S frozen
//! ([`losses`]: `L_dis`, `L_sv`, `L_imc`, `L_sym`) and an S step with V frozen (`L_adv`,
//! `L_sv,pair`, `L_fc`), each with Adam, plus a moving average of S for sampling.
//!
//! Three parts, a folder each: [`train`] (the trainer), [`eval`] (judging V and S with a few
//! labels) and [`synth`] (the renderer of labeled synthetic collections).
//!
//! With a few labeled images (paper Sec. 5; docs/method.md, "Evaluation"): [`labeled`] reads a
//! labeled folder, [`calibrate`] fits the map from V's frame to the labels' and stores it in the
//! checkpoint, [`eval::evaluate`] scores calibrated predictions with the paper's [`metrics`], and
//! [`baseline`] is the frozen-feature regressor (after the paper's VGG-View baseline). [`refinable`] writes
//! a trained model that `train --init` refines on a new collection.

pub mod error;
pub mod eval;
pub mod synth;
pub mod train;

// The modules under their short paths (`ssv_train::losses`, `ssv_train::calibrate`, ...), as the
// binary, the tests and embedding applications name them.
pub use eval::{baseline, calibrate, critic, kid, labeled, metrics, samples, supervised};
pub use train::{
    augment, bench, config, data, losses, optim, perceptual, refinable, run, sampling, session,
    trainer, visuals,
};

pub use config::TrainConfig;
pub use error::TrainError;
pub use trainer::{StepLosses, TrainState, Trainer};
