//! Loading the authors' released VPNet weights (docs/method.md, "Networks"; `weights-format.md`).
//!
//! Their network descends from a progressive-growing discriminator with nine resolution
//! levels, indexed so that level 8 runs at 4x4 and level `k` at `4 * 2^(8 - k)`: at 128 px the
//! levels used are 3 (128^2) to 8. Their forward pass discards level 3's output and restarts
//! from level 4's `from_rgb` (docs/method.md, "Networks"), which is what `VConfig::skip_first_block`
//! reproduces. Levels 0-2 and the other `from_rgb` convs are leftovers of progressive growing:
//! they are read and listed in [`Checkpoint::ignored`], not computed.
//!
//! Their equalized-lr layers store the raw N(0, 1) weight as `weight_orig`, exactly what our
//! `weight` is, so renaming is all the conversion there is.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;

use super::{Checkpoint, CheckpointError, Origin};
use crate::config::ModelConfig;

/// The released network's levels, as described in the module doc.
const STEM_LEVEL: usize = 3;
const FIRST_BLOCK_LEVEL: usize = 3;
const FINAL_LEVEL: usize = 8;

const ANGLES: [(&str, &str); 3] = [("a", "azimuth"), ("e", "elevation"), ("t", "tilt")];

/// Whether a file's tensor names are those of the released VPNet state dict.
pub fn looks_official<'a>(names: impl IntoIterator<Item = &'a String>) -> bool {
    names.into_iter().any(|n| {
        let n = n.strip_prefix("module.").unwrap_or(n);
        n.starts_with("class_linear.")
            || n.starts_with("progression.")
            || n.starts_with("from_rgb.")
    })
}

/// What one released tensor becomes.
#[derive(Debug, PartialEq, Eq)]
pub enum Mapped {
    /// Its ssv-rs name.
    Ssv(String),
    /// A progressive-growing leftover the forward pass never reads.
    Unused,
}

/// Maps a released tensor name (with or without `module.`) to its ssv-rs name; `None` for a
/// name that does not belong to the released network.
pub fn map_name(name: &str) -> Option<Mapped> {
    let name = name.strip_prefix("module.").unwrap_or(name);
    let (module, param) = name.rsplit_once('.')?;
    let param = match param {
        "weight_orig" => "weight",
        "bias" => "bias",
        _ => return None,
    };
    let layer = |m: &str| Some(Mapped::Ssv(format!("v.{m}.{param}")));
    let parts: Vec<&str> = module.split('.').collect();
    match parts.as_slice() {
        ["from_rgb", level, "conv"] => match level.parse::<usize>().ok()? {
            l if l == STEM_LEVEL => layer("stem"),
            l if l == STEM_LEVEL + 1 => layer("stem_skip"),
            l if l <= FINAL_LEVEL => Some(Mapped::Unused),
            _ => None,
        },
        ["progression", level, "conv", idx, "conv"] => {
            let conv = match *idx {
                "0" => "conv1",
                "3" => "conv2",
                _ => return None,
            };
            match level.parse::<usize>().ok()? {
                l if l < FIRST_BLOCK_LEVEL => Some(Mapped::Unused),
                l if l < FINAL_LEVEL => layer(&format!("blocks.{}.{conv}", l - FIRST_BLOCK_LEVEL)),
                l if l == FINAL_LEVEL => layer(&format!("final.{conv}")),
                _ => None,
            }
        }
        ["class_linear", "linear"] => layer("score"),
        ["z_linear", "linear"] => layer("style"),
        [head, rest @ ..] => {
            let (kind, angle) = head.rsplit_once('_')?;
            let (_, angle) = ANGLES.iter().find(|(short, _)| *short == angle)?;
            match (kind, rest) {
                ("head_fc", ["0", "linear"]) => layer(&format!("{angle}.fc")),
                ("head_x2_y2_mag", ["linear"]) => layer(&format!("{angle}.log_ccss")),
                ("head_sin_cos_direc", ["linear"]) => layer(&format!("{angle}.sign")),
                _ => None,
            }
        }
        _ => None,
    }
}

/// Converts a released state dict into an `official` checkpoint, validating it.
pub fn from_state_dict(
    tensors: HashMap<String, Tensor>,
    path: &Path,
) -> Result<Checkpoint, CheckpointError> {
    let mut config = ModelConfig::preset("official").expect("official is a preset");
    config.s = None;
    let mut renamed = HashMap::new();
    let mut ignored = Vec::new();
    let mut unknown = Vec::new();
    for (name, tensor) in tensors {
        match map_name(&name) {
            Some(Mapped::Ssv(ssv)) => {
                renamed.insert(ssv, tensor);
            }
            Some(Mapped::Unused) => ignored.push(name),
            None => unknown.push((name, tensor.dims().to_vec())),
        }
    }
    // Sizes are read off the file where it has them (the style size differs between
    // categories); validation below then checks every shape against them.
    let rows = |name: &str| renamed.get(name).map(|t: &Tensor| t.dims()[0]);
    let v = &mut config.v;
    v.stem_channels = rows("v.stem.weight").unwrap_or(v.stem_channels);
    for (i, c) in v.block_channels.iter_mut().enumerate() {
        *c = rows(&format!("v.blocks.{i}.conv1.weight")).unwrap_or(*c);
    }
    v.final_channels = rows("v.final.conv1.weight").unwrap_or(v.final_channels);
    v.head_channels = rows("v.azimuth.fc.weight").unwrap_or(v.head_channels);
    v.style_dim = rows("v.style.weight").unwrap_or(v.style_dim);
    ignored.sort();
    let checkpoint = Checkpoint {
        config,
        calibration: None,
        extra_metadata: Default::default(),
        tensors: renamed,
        origin: Origin::Official,
        ignored,
    };
    let mut report = checkpoint
        .check()
        .map_err(|source| CheckpointError::Candle {
            path: path.into(),
            source,
        })?;
    unknown.sort();
    report.unexpected.extend(unknown);
    if report.is_empty() {
        Ok(checkpoint)
    } else {
        Err(CheckpointError::Mismatch {
            path: path.into(),
            preset: "official".into(),
            report,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ssv(name: &str) -> Option<Mapped> {
        Some(Mapped::Ssv(name.into()))
    }

    #[test]
    fn released_names_map_to_ssv_names() {
        assert_eq!(
            map_name("module.from_rgb.3.conv.weight_orig"),
            ssv("v.stem.weight")
        );
        assert_eq!(map_name("from_rgb.4.conv.bias"), ssv("v.stem_skip.bias"));
        assert_eq!(
            map_name("from_rgb.0.conv.weight_orig"),
            Some(Mapped::Unused)
        );
        assert_eq!(
            map_name("progression.3.conv.0.conv.weight_orig"),
            ssv("v.blocks.0.conv1.weight")
        );
        assert_eq!(
            map_name("progression.7.conv.3.conv.bias"),
            ssv("v.blocks.4.conv2.bias")
        );
        assert_eq!(
            map_name("progression.8.conv.3.conv.weight_orig"),
            ssv("v.final.conv2.weight")
        );
        assert_eq!(
            map_name("progression.1.conv.0.conv.bias"),
            Some(Mapped::Unused)
        );
        assert_eq!(
            map_name("class_linear.linear.weight_orig"),
            ssv("v.score.weight")
        );
        assert_eq!(map_name("z_linear.linear.bias"), ssv("v.style.bias"));
        assert_eq!(
            map_name("head_fc_e.0.linear.weight_orig"),
            ssv("v.elevation.fc.weight")
        );
        assert_eq!(
            map_name("head_x2_y2_mag_t.linear.bias"),
            ssv("v.tilt.log_ccss.bias")
        );
        assert_eq!(
            map_name("module.head_sin_cos_direc_a.linear.weight_orig"),
            ssv("v.azimuth.sign.weight")
        );
        for bad in [
            "head_fc_x.0.linear.bias",
            "progression.9.conv.0.conv.bias",
            "foo.weight",
            "z_linear.linear.weight",
        ] {
            assert_eq!(map_name(bad), None, "{bad}");
        }
    }
}
