//! `ssv-infer export`: the ONNX model it writes passes onnx's checker and, run by ONNX Runtime
//! (`scripts/python/onnx_check.py`), gives the angles `ssv-infer predict` prints for the same
//! images to 0.01 degrees: calibrated (linear, rotation) and uncalibrated models, the released
//! network's layout, at a dynamic and a fixed batch, at the lowest, default and highest opsets. Needs python3 with numpy,
//! safetensors, onnx and onnxruntime (`.ci/run` installs them).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use image::{Rgb, RgbImage};
use serde_json::Value;
use ssv_core::calibration::{CalibrationMap, LinearMap};
use ssv_core::{Calibration, Checkpoint, ModelConfig};
use ssv_infer::preprocess;

const BIN: &str = env!("CARGO_BIN_EXE_ssv-infer");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn random_checkpoint(cfg: ModelConfig, calibration: Option<Calibration>) -> Checkpoint {
    let mut checkpoint = ssv_infer::cli::bench::random_checkpoint(&cfg, &Device::Cpu).unwrap();
    checkpoint.calibration = calibration;
    checkpoint
}

/// `R_x(20 deg) R_y(30 deg)`: a rotation calibration that moves every angle.
fn rotation_calibration() -> Calibration {
    let (a, b) = (20f64.to_radians(), 30f64.to_radians());
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, a.cos(), -a.sin()],
        [0.0, a.sin(), a.cos()],
    ];
    let ry = [
        [b.cos(), 0.0, b.sin()],
        [0.0, 1.0, 0.0],
        [-b.sin(), 0.0, b.cos()],
    ];
    let matrix =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rx[i][k] * ry[k][j]).sum()));
    Calibration {
        map: CalibrationMap::Rotation { matrix },
        images: vec![],
    }
}

fn linear_calibration() -> Calibration {
    Calibration {
        map: CalibrationMap::Linear {
            azimuth: LinearMap {
                slope: -1.5,
                intercept_deg: 12.0,
            },
            elevation: LinearMap::IDENTITY,
            tilt: LinearMap {
                slope: 0.5,
                intercept_deg: -3.0,
            },
        },
        images: vec![],
    }
}

/// 16 images of assorted sizes and contents (smooth gradients plus noise), as PNG files.
fn write_images(dir: &Path) -> Vec<PathBuf> {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 56) as u8
    };
    let sizes = [(32, 32), (40, 30), (64, 64), (30, 45), (33, 33), (100, 80)];
    (0..16)
        .map(|i| {
            let (w, h) = sizes[i % sizes.len()];
            let img = RgbImage::from_fn(w, h, |x, y| {
                let g = ((x * 255 / w) as u8, (y * 255 / h) as u8, (i * 15) as u8);
                Rgb([
                    g.0.wrapping_add(next() / 4),
                    g.1.wrapping_add(next() / 4),
                    g.2.wrapping_add(next() / 4),
                ])
            });
            let path = dir.join(format!("{i:02}.png"));
            img.save(&path).unwrap();
            path
        })
        .collect()
}

/// `ssv-infer predict`'s calibrated and raw angles (degrees) per image, in input order.
fn predicted(model: &Path, images: &[PathBuf]) -> (Vec<f64>, Vec<f64>) {
    let out = Command::new(BIN)
        .args(["predict", "--model"])
        .arg(model)
        .args(images)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (mut calibrated, mut raw) = (Vec::new(), Vec::new());
    for line in String::from_utf8(out.stdout).unwrap().lines() {
        let record: Value = serde_json::from_str(line).unwrap();
        for angle in ["azimuth_deg", "elevation_deg", "tilt_deg"] {
            calibrated.push(record[angle].as_f64().unwrap());
            raw.push(record["raw"][angle].as_f64().unwrap());
        }
    }
    assert_eq!(calibrated.len(), images.len() * 3);
    (calibrated, raw)
}

/// The images as V reads them, and what `predict` said of them, for the Python check.
fn write_case(path: &Path, resolution: u32, images: &[PathBuf], model: &Path) {
    let prepared: Vec<RgbImage> = images
        .iter()
        .map(|p| preprocess::prepare(&preprocess::load_image(p).unwrap(), resolution).unwrap())
        .collect();
    let tensor = preprocess::to_tensor(&prepared, &Device::Cpu).unwrap();
    let (calibrated, raw) = predicted(model, images);
    let n = images.len();
    let tensors = HashMap::from([
        ("images".to_string(), tensor),
        (
            "viewpoint_deg".to_string(),
            Tensor::from_vec(calibrated, (n, 3), &Device::Cpu).unwrap(),
        ),
        (
            "raw_viewpoint_deg".to_string(),
            Tensor::from_vec(raw, (n, 3), &Device::Cpu).unwrap(),
        ),
    ]);
    candle_core::safetensors::save(&tensors, path).unwrap();
}

/// Exports `model` with `extra` flags and checks it with ONNX Runtime; returns the report.
fn export_and_check(dir: &Path, model: &Path, extra: &[&str], images: &[PathBuf]) -> Value {
    let onnx = dir.join("model.onnx");
    let out = Command::new(BIN)
        .args(["export", "--model"])
        .arg(model)
        .arg("--out")
        .arg(&onnx)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let resolution = Checkpoint::load(model, &Device::Cpu)
        .unwrap()
        .config
        .v
        .resolution as u32;
    let case = dir.join("case.safetensors");
    write_case(&case, resolution, images, model);
    let check = Command::new("python3")
        .arg(Path::new(ROOT).join("../scripts/python/onnx_check.py"))
        .arg(&onnx)
        .arg(&case)
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&check.stdout);
    assert!(
        check.status.success(),
        "onnx_check failed for {extra:?}:\n{stdout}\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[test]
fn onnx_runtime_gives_predicts_angles() {
    let dir = tempfile::tempdir().unwrap();
    let images = write_images(dir.path());
    // The released network's layout (`official`): its first block skipped, the image pooled
    // before a second stem.
    let mut released = ModelConfig::tiny();
    released.v.skip_first_block = true;
    let cases: [(&str, ModelConfig, Option<Calibration>, &[&str]); 4] = [
        (
            "linear",
            ModelConfig::tiny(),
            Some(linear_calibration()),
            &["--opset", "13"],
        ),
        (
            "rotation",
            ModelConfig::tiny(),
            Some(rotation_calibration()),
            &["--opset", "20"],
        ),
        ("none", ModelConfig::tiny(), None, &["--batch", "1"]),
        ("released", released, Some(linear_calibration()), &[]),
    ];
    for (name, cfg, calibration, extra) in cases {
        let model = dir.path().join(format!("{name}.safetensors"));
        random_checkpoint(cfg, calibration).save(&model).unwrap();
        let report = export_and_check(dir.path(), &model, extra, &images);
        assert_eq!(report["images"], 16, "{report}");
        let calibration = report["calibration"].as_str().unwrap();
        match name {
            "none" => assert_eq!(calibration, "none"),
            "released" => assert!(calibration.contains("linear"), "{calibration}"),
            method => assert!(calibration.contains(method), "{calibration}"),
        }
    }
    // The bundled model: real weights, its own linear calibration, the default options.
    let bundled = Path::new(ROOT).join("assets/heads-mini.safetensors");
    let report = export_and_check(dir.path(), &bundled, &[], &images);
    assert!(report["calibration"].as_str().unwrap().contains("linear"));
    for key in ["ssv.preprocessing", "ssv.resolution", "ssv.v_config"] {
        assert!(
            report["metadata_keys"]
                .as_array()
                .unwrap()
                .contains(&key.into()),
            "{report}"
        );
    }
}

#[test]
fn bad_export_options_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_checkpoint(ModelConfig::tiny(), None)
        .save(&model)
        .unwrap();
    for extra in [["--opset", "12"], ["--batch", "0"], ["--batch", "many"]] {
        let out = Command::new(BIN)
            .args(["export", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(dir.path().join("m.onnx"))
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{extra:?}");
        assert!(!dir.path().join("m.onnx").exists());
    }
    let out = Command::new(BIN)
        .args(["export", "--model"])
        .arg(dir.path().join("missing.safetensors"))
        .arg("--out")
        .arg(dir.path().join("m.onnx"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("missing.safetensors"), "{stderr}");
}
