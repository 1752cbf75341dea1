//! `ssv-train presets`.

use anyhow::Result;
use clap::Args;
use ssv_core::config::PRESETS;
use std::collections::BTreeMap;
use std::process::ExitCode;

use super::preset;

/// List the presets with their resolution, style size and GMACs per image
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
        table.insert(
            name,
            serde_json::json!({
                "resolution": cfg.v.resolution,
                "style_dim": cfg.v.style_dim,
                "v_gmacs": cfg.v.macs_per_image() as f64 * 1e-9,
                "s_gmacs": cfg.s.as_ref().map_or(0.0, |s| s.macs_per_image() as f64 * 1e-9),
            }),
        );
    }
    if json {
        println!("{}", serde_json::to_string(&table)?);
    } else {
        println!(
            "{:<14} {:>10} {:>10} {:>10} {:>10}",
            "preset", "resolution", "style", "V GMACs", "S GMACs"
        );
        for (name, v) in &table {
            println!(
                "{name:<14} {:>10} {:>10} {:>10.3} {:>10.3}",
                v["resolution"].as_u64().unwrap_or(0),
                v["style_dim"].as_u64().unwrap_or(0),
                v["v_gmacs"].as_f64().unwrap_or(0.0),
                v["s_gmacs"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
