//! The README's first command: `ssv-infer predict` with the bundled model on the bundled
//! samples, from the repository as cloned. Every sample (those `labels.csv` beside them lists,
//! with the renderer's ground truth) must get finite, calibrated angles and an overlay. The
//! refinable model beside it is the same V with its S, for `ssv-train train --init`.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// The repository's root, where the README's command runs: the folder above this crate's.
fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("ssv-infer lies in the workspace's root")
}

/// The bundled files, as the README names them (from the repository's root).
const MODEL: &str = "ssv-infer/assets/heads-mini.safetensors";
const SAMPLES: &str = "ssv-infer/assets/samples";
const REFINABLE: &str = "ssv-infer/assets/heads-mini-refinable.safetensors";

#[test]
fn the_refinable_model_is_the_bundled_v_with_its_s() {
    let load = |p: &str| {
        ssv_core::Checkpoint::load(repo().join(p), &candle_core::Device::Cpu)
            .unwrap_or_else(|e| panic!("{p}: {e}"))
    };
    let (v, refinable) = (load(MODEL), load(REFINABLE));
    assert_eq!(v.config, refinable.config);
    let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (name, t) in &v.tensors {
        assert_eq!(values(t), values(&refinable.tensors[name]), "{name}");
    }
    for part in ["s.", "s_ema."] {
        assert!(
            refinable.tensors.keys().any(|k| k.starts_with(part)),
            "{part}"
        );
    }
    assert!(!refinable.tensors.keys().any(|k| k.starts_with("train.")));
}

#[test]
fn the_readme_opens_with_the_bundled_model_command() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let first_block = readme
        .split("```sh")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("a first sh block");
    for needle in ["ssv-infer", "predict", MODEL, SAMPLES, "--overlay-dir"] {
        assert!(
            first_block.contains(needle),
            "{needle} missing from:\n{first_block}"
        );
    }
}

#[test]
fn the_bundled_model_predicts_the_bundled_samples() {
    let tmp = tempfile::tempdir().unwrap();
    let overlays = tmp.path().join("overlays");
    let out = Command::new(env!("CARGO_BIN_EXE_ssv-infer"))
        .current_dir(repo())
        .args(["predict", "--model", MODEL, "--overlay-dir"])
        .arg(&overlays)
        .arg(SAMPLES)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let labels = std::fs::read_to_string(repo().join(SAMPLES).join("labels.csv")).unwrap();
    let truth: HashMap<String, [f64; 3]> = labels
        .lines()
        .skip(1)
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let name = Path::new(f[0])
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned();
            (name, [1, 2, 3].map(|i| f[i].parse().unwrap()))
        })
        .collect();
    let lines: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), truth.len(), "one line per sample");
    assert_eq!(std::fs::read_dir(&overlays).unwrap().count(), truth.len());
    for line in &lines {
        let name = Path::new(line["path"].as_str().unwrap())
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        assert!(truth.contains_key(&name), "{name} is not a listed sample");
        for key in ["azimuth_deg", "elevation_deg", "tilt_deg"] {
            assert!(line[key].as_f64().unwrap().is_finite(), "{line}");
            // Calibrated: the top-level angles are not V's raw ones.
            assert_ne!(line[key], line["raw"][key], "{line}");
        }
    }
}
