//! The checkpoint format (`weights-format.md`) against a second implementation in Python.
//!
//! - Rust writes a checkpoint; Python's `safetensors` package and a hand-written parser of the
//!   container read it back: names, shapes, every value's bits and the metadata JSON.
//! - Python writes checkpoints (f32, f16, one tensor missing, a hand-written calibration) and
//!   Rust loads them.
//! - `scripts/python/ssv_reference.py`, an independent float64 numpy implementation of V's
//!   inference pass, agrees with `ViewpointNet::predict` on every head, and its tensor-shape
//!   formulas (written from the document) agree with `ssv_core::shapes` for every preset.
//! - The generated sections of `weights-format.md` are current.
//!
//! Needs `python3` with `safetensors` and `numpy`; without them the tests fail and say what to
//! install (CI installs them), rather than passing without having checked anything.

use std::collections::{BTreeMap, HashMap};
use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};
use ssv_core::calibration::{CalibrationMap, LinearMap};
use ssv_core::checkpoint::{prefix, Checkpoint, CheckpointError};
use ssv_core::config::PRESETS;
use ssv_core::shapes::{parameter_count, synthesis_net_shapes, viewpoint_net_shapes, ShapeTable};
use ssv_core::{Calibration, ModelConfig, VConfig, VOutput};

const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");

/// Runs `python3 args...`, failing the test with its stderr; returns its stdout.
fn python(args: &[&dyn AsRef<OsStr>]) -> String {
    static READY: OnceLock<Result<(), String>> = OnceLock::new();
    let ready = READY.get_or_init(|| {
        let probe = Command::new("python3")
            .args(["-c", "import safetensors, numpy"])
            .output();
        match probe {
            Ok(out) if out.status.success() => Ok(()),
            Ok(out) => Err(String::from_utf8_lossy(&out.stderr).into_owned()),
            Err(e) => Err(format!("cannot run python3: {e}")),
        }
    });
    if let Err(why) = ready {
        panic!(
            "these tests need python3 with the safetensors and numpy packages: \
             run `python3 -m pip install safetensors numpy`\n{why}"
        );
    }
    let out = Command::new("python3")
        .args(args.iter().map(|a| a.as_ref()))
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "python3 failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("python3 prints UTF-8")
}

/// Runs a script from `scripts/python`.
fn run_python(name: &str, args: &[&dyn AsRef<OsStr>]) {
    let script = Path::new(MANIFEST_DIR).join("../scripts/python").join(name);
    let mut all: Vec<&dyn AsRef<OsStr>> = vec![&script];
    all.extend_from_slice(args);
    python(&all);
}

/// Deterministic pseudo-random values, uniform with unit variance (like the N(0, 1) weights).
fn uniform(shape: &[usize], seed: u64) -> Tensor {
    let data: Vec<f32> = lcg::uniform_values(shape.iter().product(), seed)
        .into_iter()
        .map(|v| (v * 3f64.sqrt()) as f32)
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

#[path = "../../ssv-core/src/test_support/lcg.rs"]
mod lcg;

/// Random values for every tensor of V and of the S parts named (biases too, so that a
/// reference that dropped a bias would disagree).
fn random_checkpoint(cfg: &ModelConfig, s_parts: &[&str]) -> Checkpoint {
    let mut table = viewpoint_net_shapes(&cfg.v, prefix::V).unwrap();
    for part in s_parts {
        table.extend(synthesis_net_shapes(cfg.s.as_ref().unwrap(), part).unwrap());
    }
    let tensors = table
        .iter()
        .enumerate()
        .map(|(i, (name, shape))| (name.clone(), uniform(shape, 1000 + i as u64)))
        .collect();
    Checkpoint::new(cfg.clone(), tensors)
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

fn linear_calibration() -> Calibration {
    Calibration {
        map: CalibrationMap::Linear {
            azimuth: LinearMap {
                slope: 1.25,
                intercept_deg: -3.5,
            },
            elevation: LinearMap::IDENTITY,
            tilt: LinearMap {
                slope: -0.75,
                intercept_deg: 0.125,
            },
        },
        images: vec![
            "biwi/01/frame_00003.png".into(),
            "biwi/02/frame_00117.png".into(),
        ],
    }
}

fn rotation_calibration() -> Calibration {
    Calibration {
        map: CalibrationMap::Rotation {
            matrix: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        },
        images: vec!["car/0001.jpg".into()],
    }
}

/// The tiny preset with V, S, its EMA, a training-state tensor, a calibration and one more
/// metadata key: every kind of content the format defines.
fn full_tiny_checkpoint() -> Checkpoint {
    let mut ckpt = random_checkpoint(&ModelConfig::tiny(), &[prefix::S, prefix::S_EMA]);
    ckpt.tensors.insert(
        "train.step".into(),
        Tensor::new(&[1234f32], &Device::Cpu).unwrap(),
    );
    ckpt.calibration = Some(linear_calibration());
    ckpt.extra_metadata
        .insert("example.note".into(), "written by python_interop.rs".into());
    ckpt
}

#[test]
fn python_reads_a_rust_checkpoint_bit_for_bit() {
    let ckpt = full_tiny_checkpoint();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rust.safetensors");
    let report_path = dir.path().join("report.json");
    ckpt.save(&path).unwrap();
    run_python("interop.py", &[&"inspect", &path, &report_path]);
    let report: Value = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();

    // The tensors start 8-byte aligned after the header.
    assert_eq!(report["header_bytes"].as_u64().unwrap() % 8, 0);
    let metadata = &report["metadata"];
    assert_eq!(metadata["ssv.format_version"], "1");
    assert_eq!(
        metadata["ssv.config"],
        serde_json::to_value(&ckpt.config).unwrap()
    );
    assert_eq!(
        metadata["ssv.calibration"],
        serde_json::to_value(ckpt.calibration.as_ref().unwrap()).unwrap()
    );
    assert_eq!(metadata["example.note"], "written by python_interop.rs");
    assert_eq!(metadata.as_object().unwrap().len(), 4);

    let tensors = report["tensors"].as_object().unwrap();
    let mut names: Vec<&String> = tensors.keys().collect();
    let mut expected: Vec<&String> = ckpt.tensors.keys().collect();
    names.sort();
    expected.sort();
    assert_eq!(names, expected);
    for (name, t) in &ckpt.tensors {
        let found = &tensors[name];
        assert_eq!(found["dtype"], "F32", "{name}");
        assert_eq!(found["shape"], json!(t.dims()), "{name}");
        let found_bits: Vec<u32> = serde_json::from_value(found["bits"].clone()).unwrap();
        assert!(found_bits == bits(t), "{name}: values differ");
    }
}

#[test]
fn rust_loads_checkpoints_written_by_python() {
    let ckpt = full_tiny_checkpoint();
    let dir = tempfile::tempdir().unwrap();
    let file = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let src = file("rust.safetensors");
    ckpt.save(&src).unwrap();
    let missing = "v.azimuth.sign.weight";
    // A calibration written by hand, as `weights-format.md` shows it.
    let hand_written = r#"{"method": "rotation", "matrix": [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
        "images": ["car/0001.jpg"]}"#;
    let jobs = json!([
        {"src": src, "dst": file("f32.safetensors"), "dtype": "f32"},
        {"src": src, "dst": file("f16.safetensors"), "dtype": "f16"},
        {"src": src, "dst": file("missing.safetensors"), "dtype": "f32", "drop": [missing]},
        {"src": src, "dst": file("cal.safetensors"), "dtype": "f32", "calibration": hand_written},
    ]);
    let jobs_path = dir.path().join("jobs.json");
    std::fs::write(&jobs_path, jobs.to_string()).unwrap();
    run_python("interop.py", &[&"rewrite", &jobs_path]);
    let dev = Device::Cpu;

    let back = Checkpoint::load(dir.path().join("f32.safetensors"), &dev).unwrap();
    assert_eq!(back.config, ckpt.config);
    assert_eq!(back.calibration, ckpt.calibration);
    assert_eq!(back.extra_metadata, ckpt.extra_metadata);
    assert_eq!(back.tensors.len(), ckpt.tensors.len());
    for (name, t) in &ckpt.tensors {
        assert!(
            bits(&back.tensors[name]) == bits(t),
            "{name}: values differ"
        );
    }

    // numpy and candle (the `half` crate) both round f32 to the nearest f16, ties to even.
    let back = Checkpoint::load(dir.path().join("f16.safetensors"), &dev).unwrap();
    for (name, t) in &ckpt.tensors {
        let rounded = t
            .to_dtype(DType::F16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let loaded = &back.tensors[name];
        assert_eq!(loaded.dtype(), DType::F32, "{name}");
        assert!(bits(loaded) == bits(&rounded), "{name}: values differ");
    }

    let err = Checkpoint::load(dir.path().join("missing.safetensors"), &dev).unwrap_err();
    let CheckpointError::Mismatch { report, .. } = &err else {
        panic!("expected a tensor mismatch, got: {err}")
    };
    assert_eq!(report.missing, vec![(missing.to_string(), vec![4, 16])]);
    assert!(report.unexpected.is_empty() && report.misshaped.is_empty());
    let msg = err.to_string();
    assert!(
        msg.contains(missing) && msg.contains("missing.safetensors"),
        "{msg}"
    );

    let back = Checkpoint::load(dir.path().join("cal.safetensors"), &dev).unwrap();
    assert_eq!(back.calibration, Some(rotation_calibration()));
}

#[test]
fn python_shape_formulas_match_ssv_core_for_every_preset() {
    let mut configs: Vec<ModelConfig> = PRESETS
        .iter()
        .map(|name| ModelConfig::preset(name).unwrap())
        .collect();
    configs.push(ModelConfig {
        preset: "tiny-skip".into(),
        v: tiny_skip_v(),
        s: None,
    });
    let dir = tempfile::tempdir().unwrap();
    let (input, output) = (
        dir.path().join("configs.json"),
        dir.path().join("shapes.json"),
    );
    std::fs::write(&input, serde_json::to_vec(&configs).unwrap()).unwrap();
    run_python("ssv_reference.py", &[&"shapes", &input, &output]);
    let tables: Vec<ShapeTable> = serde_json::from_slice(&std::fs::read(&output).unwrap()).unwrap();
    assert_eq!(tables.len(), configs.len());
    for (cfg, python) in configs.iter().zip(tables) {
        let mut rust = viewpoint_net_shapes(&cfg.v, prefix::V).unwrap();
        if let Some(s) = &cfg.s {
            rust.extend(synthesis_net_shapes(s, prefix::S).unwrap());
        }
        assert_eq!(python, rust, "{}", cfg.preset);
    }
}

/// The released layout (`skip_first_block`) at test size, with every channel count distinct
/// so that a reference mixing up two of them fails.
fn tiny_skip_v() -> VConfig {
    VConfig {
        resolution: 32,
        stem_channels: 6,
        block_channels: vec![8, 12, 10],
        final_channels: 14,
        head_channels: 9,
        style_dim: 5,
        skip_first_block: true,
    }
}

/// Runs the numpy reference on `images` and compares every head with `predict`.
fn assert_predict_matches_numpy(cfg: &ModelConfig, images: &Tensor) {
    let ckpt = random_checkpoint(cfg, &[]);
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("v.safetensors");
    let input = dir.path().join("images.safetensors");
    let output = dir.path().join("out.safetensors");
    ckpt.save(&model).unwrap();
    candle_core::safetensors::save(&HashMap::from([("images", images.clone())]), &input).unwrap();
    run_python("ssv_reference.py", &[&"predict", &model, &input, &output]);
    let reference = candle_core::safetensors::load(&output, &Device::Cpu).unwrap();

    let net = ckpt.viewpoint_net().unwrap();
    // Unfrozen: direct convolution. Frozen (what `ssv-infer` runs): Winograd for the 3x3 convs
    // with enough pixels.
    for net in [net.clone(), net.freeze().unwrap()] {
        assert_heads_match(cfg, &net.predict(images).unwrap(), &reference);
    }
}

fn assert_heads_match(cfg: &ModelConfig, out: &VOutput, reference: &HashMap<String, Tensor>) {
    let out = out.clone();
    let mut ours = vec![
        ("score".to_string(), out.score),
        ("style".to_string(), out.style),
    ];
    for (angle, head) in [
        ("azimuth", out.heads.azimuth),
        ("elevation", out.heads.elevation),
        ("tilt", out.heads.tilt),
    ] {
        ours.push((format!("{angle}.log_ccss"), head.log_ccss));
        ours.push((format!("{angle}.sign_logits"), head.sign_logits));
    }
    assert_eq!(reference.len(), ours.len());
    for (name, ours) in ours {
        let expected = &reference[&name];
        assert_eq!(expected.dims(), ours.dims(), "{name}");
        let expected = expected.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let ours = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Relative to the output's magnitude: elementwise relative error is meaningless for
        // entries near zero.
        let scale = expected.iter().fold(0f64, |m, x| m.max(x.abs()));
        let err = expected
            .iter()
            .zip(&ours)
            .fold(0f64, |m, (e, o)| m.max((e - *o as f64).abs()));
        assert!(
            scale > 1e-3 && err <= 1e-4 * scale,
            "{} {name}: max error {err:e} vs magnitude {scale:e}",
            cfg.preset
        );
    }
}

fn random_images(b: usize, r: usize, seed: u64) -> Tensor {
    (uniform(&[b, 3, r, r], seed) / 3f64.sqrt()).unwrap()
}

#[test]
fn predict_matches_the_numpy_reference_on_the_tiny_preset() {
    let cfg = ModelConfig::tiny();
    assert_predict_matches_numpy(&cfg, &random_images(3, cfg.v.resolution, 7));
}

#[test]
fn predict_matches_the_numpy_reference_on_the_released_layout() {
    let cfg = ModelConfig {
        preset: "tiny-skip".into(),
        v: tiny_skip_v(),
        s: None,
    };
    assert_predict_matches_numpy(&cfg, &random_images(3, cfg.v.resolution, 8));
}

#[test]
fn predict_matches_the_numpy_reference_where_it_runs_winograd() {
    // Channels wide enough for the frozen net's 8x8 block to run by Winograd at batch 4.
    let cfg = ModelConfig {
        preset: "wide-skip".into(),
        v: VConfig {
            stem_channels: 16,
            block_channels: vec![24, 128, 256],
            final_channels: 256,
            ..tiny_skip_v()
        },
        s: None,
    };
    assert_predict_matches_numpy(&cfg, &random_images(4, cfg.v.resolution, 9));
}

// ---------------------------------------------------------------------------------------------
// The generated sections of weights-format.md

const DOC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../weights-format.md");
const UPDATE_VAR: &str = "SSV_UPDATE_DOCS";

fn json_block(json: String) -> String {
    format!("```json\n{json}\n```\n")
}

/// One table per network: a row per tensor name, a column per preset.
fn shape_table(title: &str, tables: &[(&str, ShapeTable)]) -> String {
    let mut rows: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    for (i, (_, table)) in tables.iter().enumerate() {
        for (name, shape) in table {
            let row = rows
                .entry(name)
                .or_insert_with(|| vec!["—".to_string(); tables.len()]);
            row[i] = format!("{shape:?}");
        }
    }
    let names: Vec<&str> = tables.iter().map(|(n, _)| *n).collect();
    let mut md = format!("| {title} | {} |\n", names.join(" | "));
    md += &format!("|---|{}\n", "---|".repeat(tables.len()));
    for (name, row) in rows {
        md += &format!("| `{name}` | {} |\n", row.join(" | "));
    }
    let counts: Vec<String> = tables
        .iter()
        .map(|(_, t)| parameter_count(t).to_string())
        .collect();
    md += &format!("| **parameters** | {} |\n", counts.join(" | "));
    md
}

fn generated_sections() -> Vec<(&'static str, String)> {
    let presets: Vec<(&str, ModelConfig)> = PRESETS
        .iter()
        .map(|&name| (name, ModelConfig::preset(name).unwrap()))
        .collect();
    let v: Vec<(&str, ShapeTable)> = presets
        .iter()
        .map(|(name, cfg)| (*name, viewpoint_net_shapes(&cfg.v, prefix::V).unwrap()))
        .collect();
    let s: Vec<(&str, ShapeTable)> = presets
        .iter()
        .map(|(name, cfg)| {
            let s = cfg.s.as_ref().unwrap();
            (*name, synthesis_net_shapes(s, prefix::S).unwrap())
        })
        .collect();
    vec![
        (
            "tiny-config",
            json_block(serde_json::to_string_pretty(&ModelConfig::tiny()).unwrap()),
        ),
        // Compact, exactly as the metadata value is written.
        (
            "calibration-examples",
            [linear_calibration(), rotation_calibration()]
                .iter()
                .map(|c| json_block(serde_json::to_string(c).unwrap()))
                .collect::<Vec<_>>()
                .join("\n"),
        ),
        (
            "shape-tables",
            shape_table("V tensor", &v) + "\n" + &shape_table("S tensor", &s),
        ),
    ]
}

/// Replaces each `<!-- BEGIN GENERATED name -->` ... `<!-- END GENERATED name -->` body.
fn regenerate(doc: &str, sections: &[(&str, String)]) -> Result<String, String> {
    let mut doc = doc.to_string();
    for (name, body) in sections {
        let begin = format!("<!-- BEGIN GENERATED {name} -->\n");
        let end = format!("<!-- END GENERATED {name} -->");
        let start = doc
            .find(&begin)
            .ok_or_else(|| format!("no `{}` marker", begin.trim()))?
            + begin.len();
        let stop = start
            + doc[start..]
                .find(&end)
                .ok_or_else(|| format!("no `{end}` marker"))?;
        doc.replace_range(start..stop, body);
    }
    Ok(doc)
}

/// The tables and JSON examples in the document are printed from `ssv_core`, never typed:
/// `SSV_UPDATE_DOCS=1 cargo test -p ssv-e2e --release --test python_interop weights_format`
/// rewrites them.
#[test]
fn weights_format_generated_sections_are_current() {
    let doc = std::fs::read_to_string(DOC).unwrap();
    let fresh = regenerate(&doc, &generated_sections()).unwrap();
    if fresh == doc {
        return;
    }
    if std::env::var_os(UPDATE_VAR).is_some() {
        ssv_core::checkpoint::write_atomic(Path::new(DOC), fresh.as_bytes()).unwrap();
    } else {
        panic!(
            "weights-format.md is out of date; regenerate it with `{UPDATE_VAR}=1 cargo test \
             -p ssv-e2e --release --test python_interop weights_format`"
        );
    }
}

/// The code block after `<!-- tested: python-snippet` in the document.
fn documented_python_snippet(doc: &str) -> &str {
    let marker = doc
        .find("<!-- tested: python-snippet")
        .expect("the snippet marker is in weights-format.md");
    let start = marker + doc[marker..].find("```python\n").expect("a python block") + 10;
    let len = doc[start..].find("```").expect("the block ends");
    &doc[start..start + len]
}

#[test]
fn the_documented_python_snippet_reads_a_checkpoint() {
    let doc = std::fs::read_to_string(DOC).unwrap();
    let ckpt = full_tiny_checkpoint();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    ckpt.save(&path).unwrap();
    let stdout = python(&[&"-c", &documented_python_snippet(&doc), &path]);
    assert!(stdout.contains("\"preset\": \"tiny\""), "{stdout}");
    assert!(stdout.contains("calibration: linear"), "{stdout}");
    for (name, t) in &ckpt.tensors {
        let dims: Vec<String> = t.dims().iter().map(|d| d.to_string()).collect();
        let shape = match dims.as_slice() {
            [one] => format!("({one},)"),
            _ => format!("({})", dims.join(", ")),
        };
        let line = format!("{name:40} float32 {shape}");
        assert!(
            stdout.lines().any(|l| l == line),
            "no `{line}` in:\n{stdout}"
        );
    }
}
