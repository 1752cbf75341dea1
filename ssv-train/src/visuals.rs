//! Pictures a person can look at: sample grids, viewpoint sweeps, loss curves.
// Placeholder until the visuals module lands.
#[derive(Debug, thiserror::Error)]
#[error("visuals")]
pub struct VisualsError;
