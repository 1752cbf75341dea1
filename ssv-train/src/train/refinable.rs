//! A refinable model: a run checkpoint's networks without its optimiser state, the file a user
//! refines on a new collection with `ssv-train train --init` (the paper's refinement,
//! Sec. 5). It holds V, S and S's moving average: under half of a run checkpoint, whose
//! Adam moments double V and S.

use std::collections::HashMap;

use ssv_core::checkpoint::{prefix, Checkpoint};

use crate::error::Result;
use crate::trainer::{check_refinable, keys};

/// The networks of `checkpoint` (V, S and S's moving average), its calibration if it has one
/// and the training config it was trained with, without the optimiser state and step that only
/// `--resume` needs.
pub fn refinable_model(checkpoint: &Checkpoint) -> Result<Checkpoint> {
    check_refinable(checkpoint)?;
    let parts = [prefix::V, prefix::S, prefix::S_EMA].map(|p| format!("{p}."));
    let tensors: HashMap<_, _> = checkpoint
        .tensors
        .iter()
        .filter(|(name, _)| parts.iter().any(|p| name.starts_with(p.as_str())))
        .map(|(name, t)| (name.clone(), t.clone()))
        .collect();
    let mut model = Checkpoint::new(checkpoint.config.clone(), tensors);
    model.calibration = checkpoint.calibration.clone();
    // How the networks were trained stays readable; a refinement starts from its own recipe.
    if let Some(config) = checkpoint.extra_metadata.get(keys::CONFIG) {
        model
            .extra_metadata
            .insert(keys::CONFIG.into(), config.clone());
    }
    Ok(model)
}
