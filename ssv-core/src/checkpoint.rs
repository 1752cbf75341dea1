//! The safetensors checkpoint format (`weights-format.md` is its specification).
//!
//! A checkpoint is a safetensors file whose metadata holds `ssv.format_version`, the whole
//! [`ModelConfig`] as JSON (`ssv.config`) and optionally a [`Calibration`] (`ssv.calibration`).
//! Tensors are stored in f32 under the networks' `VarBuilder` paths: `v.` for V, `s.` for S,
//! `s_ema.` for the moving average of S, `train.` for training state. Loading accepts f16 and
//! bf16 too, and the authors' released VPNet state dict (see [`official`]).
//!
//! Loading validates every name, shape and dtype against the shapes the config implies and
//! reports exactly what is missing, unexpected or mis-shaped. Saving is atomic: the file is
//! written beside its destination, synced, and renamed over it.

pub mod official;

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::calibration::Calibration;
use crate::config::ModelConfig;
use crate::shapes::{synthesis_net_shapes, viewpoint_net_shapes, ShapeTable};
use crate::{SynthesisNet, ViewpointNet};

/// Version written to `ssv.format_version`.
pub const FORMAT_VERSION: u32 = 1;

/// Metadata keys.
pub mod keys {
    pub const FORMAT_VERSION: &str = "ssv.format_version";
    pub const CONFIG: &str = "ssv.config";
    pub const CALIBRATION: &str = "ssv.calibration";
}

/// Tensor-name prefixes of the parts a checkpoint can hold.
pub mod prefix {
    pub const V: &str = "v";
    pub const S: &str = "s";
    pub const S_EMA: &str = "s_ema";
    /// Training state (optimiser moments, step, RNG): not validated against the config.
    pub const TRAIN: &str = "train";
}

/// What is wrong with a checkpoint's tensors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TensorReport {
    pub missing: Vec<(String, Vec<usize>)>,
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// (name, expected, found)
    pub misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl TensorReport {
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.misshaped.is_empty()
    }
}

impl fmt::Display for TensorReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (name, shape) in &self.missing {
            writeln!(f, "  missing    {name} {shape:?}")?;
        }
        for (name, expected, found) in &self.misshaped {
            writeln!(
                f,
                "  mis-shaped {name}: expected {expected:?}, found {found:?}"
            )?;
        }
        for (name, shape) in &self.unexpected {
            writeln!(f, "  unexpected {name} {shape:?}")?;
        }
        Ok(())
    }
}

/// Why a checkpoint could not be read or written. Every variant names the file. A variant
/// with a `source` leaves it out of its message: `source()` returns it, so that a report of the
/// whole chain names it once.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: cannot read the checkpoint")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot write the checkpoint")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a valid safetensors file: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: metadata: {reason}")]
    Metadata { path: PathBuf, reason: String },
    #[error("{path}: tensor {name} has dtype {dtype}; checkpoints hold f32, f16 or bf16")]
    DType {
        path: PathBuf,
        name: String,
        dtype: String,
    },
    #[error("{path}: tensors do not match the config (preset {preset}):\n{report}")]
    Mismatch {
        path: PathBuf,
        preset: String,
        report: TensorReport,
    },
    #[error("{path}: the tensors cannot be read")]
    Candle {
        path: PathBuf,
        source: candle_core::Error,
    },
}

/// Where a loaded checkpoint came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// Written by ssv-rs.
    Ssv,
    /// The authors' released VPNet weights, renamed on load (see [`official`]).
    Official,
}

/// A checkpoint in memory.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub config: ModelConfig,
    pub calibration: Option<Calibration>,
    /// Metadata beyond the keys in [`keys`] (kept on save).
    pub extra_metadata: BTreeMap<String, String>,
    /// Tensors by their ssv-rs names.
    pub tensors: HashMap<String, Tensor>,
    pub origin: Origin,
    /// Source tensors that were read but are unused by the forward pass (official files only).
    pub ignored: Vec<String>,
}

impl Checkpoint {
    /// A checkpoint of the given networks' variables (names as the `VarBuilder` paths).
    pub fn new(config: ModelConfig, tensors: HashMap<String, Tensor>) -> Self {
        Self {
            config,
            calibration: None,
            extra_metadata: BTreeMap::new(),
            tensors,
            origin: Origin::Ssv,
            ignored: Vec::new(),
        }
    }

    /// Reads and validates a checkpoint; tensors are converted to f32 on `device`.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self, CheckpointError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
            path: path.into(),
            source,
        })?;
        Self::from_bytes(&bytes, path, device)
    }

    /// As [`Self::load`] from bytes in memory; `path` is only used in error messages.
    pub fn from_bytes(bytes: &[u8], path: &Path, device: &Device) -> Result<Self, CheckpointError> {
        let format_err = |reason: String| CheckpointError::Format {
            path: path.into(),
            reason,
        };
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| format_err(e.to_string()))?;
        let st =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| format_err(e.to_string()))?;
        let metadata = header.metadata().clone().unwrap_or_default();

        let mut tensors = HashMap::new();
        for (name, view) in st.iter() {
            tensors.insert(name.to_string(), to_f32_tensor(&view, name, path, device)?);
        }

        if !metadata.contains_key(keys::FORMAT_VERSION) && official::looks_official(tensors.keys())
        {
            return official::from_state_dict(tensors, path);
        }
        let checkpoint = Self::from_parts(metadata, tensors, path)?;
        checkpoint.validate(path)?;
        Ok(checkpoint)
    }

    fn from_parts(
        mut metadata: HashMap<String, String>,
        tensors: HashMap<String, Tensor>,
        path: &Path,
    ) -> Result<Self, CheckpointError> {
        let meta_err = |reason: String| CheckpointError::Metadata {
            path: path.into(),
            reason,
        };
        let version = metadata.remove(keys::FORMAT_VERSION).ok_or_else(|| {
            meta_err(format!(
                "no `{}` key: not an ssv-rs checkpoint (nor the released VPNet state dict)",
                keys::FORMAT_VERSION
            ))
        })?;
        match version.parse::<u32>() {
            Ok(v) if v <= FORMAT_VERSION => {}
            _ => {
                return Err(meta_err(format!(
                "unsupported format version {version:?} (this build reads up to {FORMAT_VERSION})"
            )))
            }
        }
        let config_json = metadata
            .remove(keys::CONFIG)
            .ok_or_else(|| meta_err(format!("no `{}` key", keys::CONFIG)))?;
        let config: ModelConfig = serde_json::from_str(&config_json)
            .map_err(|e| meta_err(format!("`{}` is not a valid config: {e}", keys::CONFIG)))?;
        config
            .validate()
            .map_err(|e| meta_err(format!("invalid config: {e}")))?;
        let calibration = metadata
            .remove(keys::CALIBRATION)
            .map(|json| {
                serde_json::from_str(&json).map_err(|e| {
                    meta_err(format!(
                        "`{}` is not a valid calibration: {e}",
                        keys::CALIBRATION
                    ))
                })
            })
            .transpose()?;
        Ok(Self {
            config,
            calibration,
            extra_metadata: metadata.into_iter().collect(),
            tensors,
            origin: Origin::Ssv,
            ignored: Vec::new(),
        })
    }

    /// The shapes every part present in this checkpoint must have: V always; S and its EMA
    /// when any of their tensors is present.
    pub fn expected_shapes(&self) -> candle_core::Result<ShapeTable> {
        let mut expected = viewpoint_net_shapes(&self.config.v, prefix::V)?;
        if let Some(s) = &self.config.s {
            for part in [prefix::S, prefix::S_EMA] {
                if self.tensors.keys().any(|k| has_prefix(k, part)) {
                    expected.extend(synthesis_net_shapes(s, part)?);
                }
            }
        }
        Ok(expected)
    }

    /// Compares names and shapes with [`Self::expected_shapes`].
    pub fn check(&self) -> candle_core::Result<TensorReport> {
        let expected = self.expected_shapes()?;
        let mut report = TensorReport::default();
        for (name, shape) in &expected {
            match self.tensors.get(name) {
                None => report.missing.push((name.clone(), shape.clone())),
                Some(t) if t.dims() != shape.as_slice() => {
                    report
                        .misshaped
                        .push((name.clone(), shape.clone(), t.dims().to_vec()))
                }
                Some(_) => {}
            }
        }
        let mut unexpected: Vec<_> = self
            .tensors
            .iter()
            .filter(|(name, _)| !expected.contains_key(*name) && !has_prefix(name, prefix::TRAIN))
            .map(|(name, t)| (name.clone(), t.dims().to_vec()))
            .collect();
        unexpected.sort();
        report.unexpected = unexpected;
        Ok(report)
    }

    fn validate(&self, path: &Path) -> Result<(), CheckpointError> {
        let report = self.check().map_err(|source| CheckpointError::Candle {
            path: path.into(),
            source,
        })?;
        if report.is_empty() {
            Ok(())
        } else {
            Err(CheckpointError::Mismatch {
                path: path.into(),
                preset: self.config.preset.clone(),
                report,
            })
        }
    }

    /// Builds V from the `v.` tensors.
    pub fn viewpoint_net(&self) -> candle_core::Result<ViewpointNet> {
        let vb = VarBuilder::from_tensors(self.tensors.clone(), DType::F32, &self.device());
        ViewpointNet::new(&self.config.v, vb.pp(prefix::V))
    }

    /// Builds S (`part` = [`prefix::S`] or [`prefix::S_EMA`]).
    pub fn synthesis_net(&self, part: &str) -> candle_core::Result<SynthesisNet> {
        let Some(cfg) = &self.config.s else {
            candle_core::bail!("this checkpoint's config has no synthesis network")
        };
        let vb = VarBuilder::from_tensors(self.tensors.clone(), DType::F32, &self.device());
        SynthesisNet::new(cfg, vb.pp(part))
    }

    fn device(&self) -> Device {
        self.tensors
            .values()
            .next()
            .map(|t| t.device().clone())
            .unwrap_or(Device::Cpu)
    }

    /// The metadata written to the file.
    pub fn metadata(&self) -> Result<HashMap<String, String>, serde_json::Error> {
        let mut metadata: HashMap<String, String> =
            self.extra_metadata.clone().into_iter().collect();
        metadata.insert(keys::FORMAT_VERSION.into(), FORMAT_VERSION.to_string());
        metadata.insert(keys::CONFIG.into(), serde_json::to_string(&self.config)?);
        if let Some(cal) = &self.calibration {
            metadata.insert(keys::CALIBRATION.into(), serde_json::to_string(cal)?);
        }
        Ok(metadata)
    }

    /// Serialises to safetensors bytes (f32 tensors, names sorted).
    pub fn to_bytes(&self) -> Result<Vec<u8>, CheckpointError> {
        let no_path = || PathBuf::from("<checkpoint>");
        let metadata = self.metadata().map_err(|e| CheckpointError::Metadata {
            path: no_path(),
            reason: e.to_string(),
        })?;
        let mut tensors = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let t = t
                .to_dtype(DType::F32)
                .and_then(|t| t.to_device(&Device::Cpu))
                .and_then(|t| t.contiguous())
                .map_err(|source| CheckpointError::Candle {
                    path: no_path(),
                    source,
                })?;
            tensors.push((name.clone(), t));
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        safetensors::serialize(tensors, Some(metadata)).map_err(|e| CheckpointError::Format {
            path: no_path(),
            reason: e.to_string(),
        })
    }

    /// Writes atomically: a temporary file beside `path`, fsync, rename, fsync of the folder.
    /// A crash at any moment leaves either the old file or the complete new one.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CheckpointError> {
        let path = path.as_ref();
        let bytes = self.to_bytes().map_err(|e| match e {
            CheckpointError::Format { reason, .. } => CheckpointError::Format {
                path: path.into(),
                reason,
            },
            CheckpointError::Metadata { reason, .. } => CheckpointError::Metadata {
                path: path.into(),
                reason,
            },
            CheckpointError::Candle { source, .. } => CheckpointError::Candle {
                path: path.into(),
                source,
            },
            other => other,
        })?;
        write_atomic(path, &bytes).map_err(|source| CheckpointError::Write {
            path: path.into(),
            source,
        })
    }
}

/// Atomic file replacement: write a sibling temporary file, sync it, rename it over `path`,
/// then sync the folder so the rename itself survives a power cut.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let file_name = path.file_name().ok_or_else(|| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, "path has no file name")
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, path)?;
        std::fs::File::open(&dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn has_prefix(name: &str, prefix: &str) -> bool {
    name.strip_prefix(prefix)
        .is_some_and(|rest| rest.starts_with('.'))
}

fn to_f32_tensor(
    view: &safetensors::tensor::TensorView<'_>,
    name: &str,
    path: &Path,
    device: &Device,
) -> Result<Tensor, CheckpointError> {
    use safetensors::Dtype as St;
    let dtype = match view.dtype() {
        St::F32 => DType::F32,
        St::F16 => DType::F16,
        St::BF16 => DType::BF16,
        other => {
            return Err(CheckpointError::DType {
                path: path.into(),
                name: name.into(),
                dtype: format!("{other:?}"),
            })
        }
    };
    Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)
        .and_then(|t| t.to_dtype(DType::F32))
        .and_then(|t| t.to_device(device))
        .map_err(|source| CheckpointError::Candle {
            path: path.into(),
            source,
        })
}
