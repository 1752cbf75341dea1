//! # ssv-core
//!
//! The networks of *Self-Supervised Viewpoint Learning From Image Collections* (Mustikovela et
//! al., CVPR 2020) in candle: the viewpoint network V (supplementary Table 4), the
//! viewpoint-aware synthesis network S (supplementary Table 5), the layers they are built from,
//! the viewpoint encoding of Sec. 3, rotations, and the safetensors checkpoint format.

pub mod collective;
pub mod double_backward;
pub mod kernels;
pub mod layers;
pub mod rotation;
pub mod viewpoint;

pub use viewpoint::Viewpoint;
pub mod config;
pub mod synthesis;
pub mod vpnet;

pub use config::{ModelConfig, SConfig, VConfig};
pub use synthesis::{Lit, SynthesisNet};
pub use vpnet::{FoldedAngleHead, InferenceLayers, VOutput, ViewpointNet};
pub mod calibration;
pub mod checkpoint;
pub mod shapes;
#[cfg(test)]
mod test_support;

pub use calibration::Calibration;
pub use checkpoint::{Checkpoint, CheckpointError};
