//! A run folder: `config.json`, `ckpt-STEP.safetensors` (the last few), `v-latest.safetensors`,
//! `metrics.jsonl`, `samples/`, `sweeps/` and `loss.png`.

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use candle_core::Device;
use ssv_core::checkpoint::{write_atomic, Checkpoint};

use crate::error::{Result, TrainError};
use crate::trainer::{keys, StepLosses, Trainer};

/// Checkpoint file name of a step.
pub fn checkpoint_name(step: u64) -> String {
    format!("ckpt-{step}.safetensors")
}

fn parse_checkpoint_name(name: &str) -> Option<u64> {
    name.strip_prefix("ckpt-")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.into(),
        source,
    }
}

#[derive(Debug, Clone)]
pub struct Run {
    dir: PathBuf,
}

impl Run {
    /// Opens (creating it if needed) a run folder.
    pub fn open(dir: &Path) -> Result<Self> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        for sub in ["samples", "sweeps"] {
            let p = dir.join(sub);
            fs::create_dir_all(&p).map_err(io(&p))?;
        }
        Ok(Self { dir: dir.into() })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// `(step, path)` of every `ckpt-STEP.safetensors`, oldest first.
    pub fn checkpoints(&self) -> Result<Vec<(u64, PathBuf)>> {
        let mut found = Vec::new();
        for entry in fs::read_dir(&self.dir).map_err(io(&self.dir))? {
            let entry = entry.map_err(io(&self.dir))?;
            if let Some(step) = entry.file_name().to_str().and_then(parse_checkpoint_name) {
                found.push((step, entry.path()));
            }
        }
        found.sort();
        Ok(found)
    }

    /// The newest checkpoint that loads as a training checkpoint. Newer ones that do not (a
    /// crash cannot leave one, but a disk or a hand can) are reported on stderr and renamed to
    /// `ckpt-STEP.safetensors.invalid`, so they are kept for inspection but neither shadow the
    /// run's real checkpoints nor count toward the ones kept.
    pub fn latest_valid(&self, device: &Device) -> Result<Option<(Checkpoint, PathBuf)>> {
        for (_, path) in self.checkpoints()?.into_iter().rev() {
            let reason = match Checkpoint::load(&path, device) {
                Ok(ckpt) if ckpt.extra_metadata.contains_key(keys::STATE) => {
                    return Ok(Some((ckpt, path)))
                }
                Ok(_) => format!("{}: no training state ({})", path.display(), keys::STATE),
                Err(e) => e.to_string(),
            };
            let aside = path.with_extension("safetensors.invalid");
            fs::rename(&path, &aside).map_err(io(&path))?;
            eprintln!(
                "warning: {reason}; passed over and renamed to {}",
                aside.display()
            );
        }
        Ok(None)
    }

    /// Writes `ckpt-STEP.safetensors` and `v-latest.safetensors` (both atomically), then
    /// deletes all but the newest `keep` run checkpoints.
    pub fn save(&self, trainer: &Trainer, keep: usize) -> Result<PathBuf> {
        let path = self.path(&checkpoint_name(trainer.step_count()));
        trainer.checkpoint()?.save(&path)?;
        trainer
            .viewpoint_checkpoint()
            .save(self.path("v-latest.safetensors"))?;
        let all = self.checkpoints()?;
        let excess = all.len().saturating_sub(keep.max(1));
        for (_, old) in all.into_iter().take(excess) {
            fs::remove_file(&old).map_err(io(&old))?;
        }
        Ok(path)
    }

    /// `config.json`: the model and training configs and the seed, as the run uses them.
    pub fn write_config(&self, trainer: &Trainer) -> Result<()> {
        let value = serde_json::json!({
            "model": trainer.model_config(),
            "train": trainer.config(),
            "seed": trainer.state().seed,
        });
        let path = self.path("config.json");
        let text = serde_json::to_string_pretty(&value).expect("configs serialise") + "\n";
        write_atomic(&path, text.as_bytes()).map_err(io(&path))
    }

    /// Opens `metrics.jsonl` for appending after dropping the lines of steps >= `from_step`
    /// (those a resumed run is about to compute again).
    pub fn metrics(&self, from_step: u64) -> Result<MetricsLog> {
        let path = self.path("metrics.jsonl");
        if path.exists() {
            let kept: Vec<String> = read_metrics(&path)?
                .into_iter()
                .filter(|(step, _)| *step < from_step)
                .map(|(_, line)| line)
                .collect();
            let mut text = kept.join("\n");
            if !text.is_empty() {
                text.push('\n');
            }
            write_atomic(&path, text.as_bytes()).map_err(io(&path))?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        Ok(MetricsLog { path, file })
    }

    /// The curves of `metrics.jsonl`: `loss_v`, `loss_s` and every term, by step.
    pub fn loss_series(&self) -> Result<Vec<crate::visuals::Series>> {
        let path = self.path("metrics.jsonl");
        let mut series: std::collections::BTreeMap<String, Vec<(f64, f64)>> = Default::default();
        for (step, line) in read_metrics(&path)? {
            let Ok(serde_json::Value::Object(map)) = serde_json::from_str(&line) else {
                continue;
            };
            for (key, value) in map {
                if matches!(key.as_str(), "step" | "images_per_s" | "seconds") {
                    continue;
                }
                if let Some(v) = value.as_f64() {
                    series.entry(key).or_default().push((step as f64, v));
                }
            }
        }
        Ok(series.into_iter().collect())
    }
}

/// `(step, line)` of each well-formed line of a metrics file (none if it does not exist).
fn read_metrics(path: &Path) -> Result<Vec<(u64, String)>> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path)(e)),
    };
    let mut out = Vec::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(io(path))?;
        let step = serde_json::from_str::<serde_json::Value>(&line)
            .ok()
            .and_then(|v| v.get("step")?.as_u64());
        if let Some(step) = step {
            out.push((step, line));
        }
    }
    Ok(out)
}

/// `metrics.jsonl`, one JSON object per step, flushed as written.
pub struct MetricsLog {
    path: PathBuf,
    file: File,
}

impl MetricsLog {
    pub fn append(&mut self, losses: &StepLosses, images_per_s: f64, seconds: f64) -> Result<()> {
        let mut map = serde_json::Map::new();
        map.insert("step".into(), losses.step.into());
        map.insert("loss_v".into(), losses.loss_v.into());
        map.insert("loss_s".into(), losses.loss_s.into());
        for (name, value) in &losses.terms {
            map.insert(name.clone(), (*value).into());
        }
        map.insert("images_per_s".into(), images_per_s.into());
        map.insert("seconds".into(), seconds.into());
        let line = serde_json::Value::Object(map).to_string();
        writeln!(self.file, "{line}").map_err(io(&self.path))?;
        self.file.flush().map_err(io(&self.path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_names_round_trip_and_sort_numerically() {
        assert_eq!(parse_checkpoint_name(&checkpoint_name(120)), Some(120));
        assert_eq!(parse_checkpoint_name("ckpt-x.safetensors"), None);
        assert_eq!(parse_checkpoint_name(".ckpt-3.safetensors.tmp-1"), None);
        let dir = tempfile::tempdir().unwrap();
        let run = Run::open(dir.path()).unwrap();
        for s in [100, 20, 3] {
            fs::write(run.path(&checkpoint_name(s)), b"x").unwrap();
        }
        let steps: Vec<u64> = run
            .checkpoints()
            .unwrap()
            .into_iter()
            .map(|(s, _)| s)
            .collect();
        assert_eq!(steps, [3, 20, 100]);
        // All three are corrupt: none is valid, and all are set aside.
        assert!(run.latest_valid(&Device::Cpu).unwrap().is_none());
        assert!(run.checkpoints().unwrap().is_empty());
        assert!(run.path("ckpt-20.safetensors.invalid").is_file());
    }

    #[test]
    fn metrics_are_truncated_at_the_resumed_step() {
        let dir = tempfile::tempdir().unwrap();
        let run = Run::open(dir.path()).unwrap();
        let mut log = run.metrics(0).unwrap();
        for step in 0..5 {
            let losses = StepLosses {
                step,
                loss_v: step as f64,
                loss_s: -(step as f64),
                terms: [("L_adv".to_string(), 0.5)].into(),
            };
            log.append(&losses, 10.0, 1.0).unwrap();
        }
        drop(log);
        let _log = run.metrics(3).unwrap();
        let series = run.loss_series().unwrap();
        let loss_v = &series.iter().find(|(n, _)| n == "loss_v").unwrap().1;
        assert_eq!(loss_v, &[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)]);
        assert!(series.iter().any(|(n, _)| n == "L_adv"));
        assert!(!series.iter().any(|(n, _)| n == "images_per_s"));
    }
}
