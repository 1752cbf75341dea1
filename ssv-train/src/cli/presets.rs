//! `ssv-train presets`.

use anyhow::Result;
use clap::Args;
use ssv_core::checkpoint::prefix;
use ssv_core::config::PRESETS;
use ssv_core::shapes::{parameter_count, synthesis_net_shapes, viewpoint_net_shapes};
use std::collections::BTreeMap;
use std::process::ExitCode;

use super::preset;

/// List the presets with their resolution, style size, GMACs per image and parameters
#[derive(Args)]
#[command(after_help = "Example:\n  ssv-train presets --json")]
pub struct PresetsArgs {
    /// JSON instead of a table
    #[arg(long)]
    pub json: bool,
}

impl PresetsArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self { json } = self;
        presets(json)
    }
}

fn presets(json: bool) -> Result<ExitCode> {
    let mut table = BTreeMap::new();
    for name in PRESETS {
        let cfg = preset(name)?;
        // The parameters are what a data-parallel step all-reduces (docs/scaling.md).
        let v_parameters = parameter_count(&viewpoint_net_shapes(&cfg.v, prefix::V)?);
        let s_parameters = match &cfg.s {
            Some(s) => parameter_count(&synthesis_net_shapes(s, prefix::S)?),
            None => 0,
        };
        table.insert(
            name,
            serde_json::json!({
                "resolution": cfg.v.resolution,
                "style_dim": cfg.v.style_dim,
                "v_gmacs": cfg.v.macs_per_image() as f64 * 1e-9,
                "s_gmacs": cfg.s.as_ref().map_or(0.0, |s| s.macs_per_image() as f64 * 1e-9),
                "v_parameters": v_parameters,
                "s_parameters": s_parameters,
            }),
        );
    }
    if json {
        println!("{}", serde_json::to_string(&table)?);
    } else {
        println!(
            "{:<14} {:>10} {:>10} {:>10} {:>10} {:>12} {:>12}",
            "preset", "resolution", "style", "V GMACs", "S GMACs", "V params", "S params"
        );
        for (name, v) in &table {
            println!(
                "{name:<14} {:>10} {:>10} {:>10.3} {:>10.3} {:>12} {:>12}",
                v["resolution"].as_u64().unwrap_or(0),
                v["style_dim"].as_u64().unwrap_or(0),
                v["v_gmacs"].as_f64().unwrap_or(0.0),
                v["s_gmacs"].as_f64().unwrap_or(0.0),
                v["v_parameters"].as_u64().unwrap_or(0),
                v["s_parameters"].as_u64().unwrap_or(0)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
