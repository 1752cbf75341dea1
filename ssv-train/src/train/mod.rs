//! The trainer (paper Sec. 3-4, supplementary B): the losses, the alternating V and S steps
//! with Adam and S's moving average, the training config and its recipes, the image-folder
//! loader, run folders and checkpoints, the progress pictures, and refinable models.

pub mod augment;
pub mod bench;
pub mod config;
pub mod data;
pub mod losses;
pub mod optim;
pub mod perceptual;
pub mod refinable;
pub mod run;
pub mod sampling;
pub mod session;
mod split;
pub mod trainer;
pub mod visuals;
