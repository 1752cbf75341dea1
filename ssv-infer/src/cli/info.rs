//! `ssv-infer info`: what a checkpoint holds (its config, docs/method.md, "Networks"; its
//! calibration, docs/method.md, "Evaluation") and what V costs per image.

use std::fmt;

use serde::Serialize;
use ssv_core::calibration::CalibrationMap;
use ssv_core::checkpoint::{prefix, Origin};
use ssv_core::shapes::{parameter_count, viewpoint_net_shapes};
use ssv_core::{Calibration, Checkpoint, ModelConfig};

#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub path: String,
    /// `ssv` (written by ssv-rs) or `official` (the released VPNet weights).
    pub origin: &'static str,
    pub config: ModelConfig,
    /// Scalars in V.
    pub parameters: usize,
    /// Tensors in the file, all parts (V, S, S's EMA, training state).
    pub tensors: usize,
    /// Source tensors read but unused by the forward pass (official files).
    pub ignored_tensors: usize,
    pub gmacs_per_image: f64,
    pub calibration: Option<Calibration>,
}

impl ModelInfo {
    pub fn new(path: &str, checkpoint: &Checkpoint) -> candle_core::Result<Self> {
        Ok(Self {
            path: path.into(),
            origin: match checkpoint.origin {
                Origin::Ssv => "ssv",
                Origin::Official => "official",
            },
            config: checkpoint.config.clone(),
            parameters: parameter_count(&viewpoint_net_shapes(&checkpoint.config.v, prefix::V)?),
            tensors: checkpoint.tensors.len(),
            ignored_tensors: checkpoint.ignored.len(),
            gmacs_per_image: checkpoint.config.v.macs_per_image() as f64 * 1e-9,
            calibration: checkpoint.calibration.clone(),
        })
    }
}

impl ModelInfo {
    /// The text report: short, with the calibration summarised (its method, map and how many
    /// images it was fitted on); `verbose` adds those images' names and the whole config.
    pub fn text(&self, verbose: bool) -> Result<String, fmt::Error> {
        use fmt::Write;
        let mut f = String::new();
        let r = self.config.v.resolution;
        writeln!(f, "file:            {}", self.path)?;
        writeln!(f, "origin:          {}", self.origin)?;
        writeln!(f, "preset:          {}", self.config.preset)?;
        writeln!(f, "parameters (V):  {}", self.parameters)?;
        writeln!(
            f,
            "GMACs per image: {:.4} (V at {r}x{r})",
            self.gmacs_per_image
        )?;
        writeln!(f, "tensors:         {}", self.tensors)?;
        writeln!(f, "ignored tensors: {}", self.ignored_tensors)?;
        match &self.calibration {
            None => writeln!(f, "calibration:     none")?,
            Some(c) => {
                writeln!(f, "calibration:     {}", summary(&c.map))?;
                writeln!(f, "                 fitted on {} images", c.images.len())?;
                if verbose {
                    for image in &c.images {
                        writeln!(f, "                   {image}")?;
                    }
                }
            }
        }
        if verbose {
            writeln!(f, "config:          {}", pretty(&self.config)?)?;
        }
        Ok(f)
    }
}

/// A calibration map in one line.
fn summary(map: &CalibrationMap) -> String {
    match map {
        CalibrationMap::Linear {
            azimuth,
            elevation,
            tilt,
        } => {
            let line = |name: &str, m: &ssv_core::calibration::LinearMap| {
                format!("{name} = {:.4} x {:+.2}", m.slope, m.intercept_deg)
            };
            format!(
                "linear: {}, {}, {} (degrees)",
                line("azimuth", azimuth),
                line("elevation", elevation),
                line("tilt", tilt)
            )
        }
        CalibrationMap::Rotation { matrix } => {
            let rows: Vec<String> = matrix
                .iter()
                .map(|r| format!("[{:.4}, {:.4}, {:.4}]", r[0], r[1], r[2]))
                .collect();
            format!("rotation: Q = [{}]", rows.join(", "))
        }
    }
}

fn pretty<T: Serialize>(value: &T) -> Result<String, fmt::Error> {
    serde_json::to_string_pretty(value).map_err(|_| fmt::Error)
}
