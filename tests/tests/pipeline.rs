//! The whole toolkit on a small synthetic collection, through the binaries: `synth` renders
//! labeled heads, `train` runs SSV on them, `supervise` trains V on the labels, `calibrate` fits
//! the linear map on 100 of them, `eval` scores the rest and `ssv-infer predict` reports the
//! calibrated angles. A calibrated V must beat predicting the mean angle.
//!
//! The calibration-beats-the-mean check uses the supervised V: at the tiny preset and a few
//! hundred steps, SSV's own V is still at the mean predictor's error (docs/performance.md),
//! which would make the assertion a coin toss.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

mod common;

fn run(binary: &str, args: &[&str]) -> Output {
    let out = Command::new(common::binary(binary))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap_or_else(|e| panic!("{binary} runs: {e}"));
    assert!(
        out.status.success(),
        "{binary} {args:?}: exit {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `calibrate` on 100 images, then `eval --json`.
fn calibrate_and_eval(model: &Path, labeled: &Path, out: &Path) -> Value {
    run(
        "ssv-train",
        &[
            "calibrate",
            "--model",
            s(model),
            "--labeled",
            s(labeled),
            "--n",
            "100",
            "--out",
            s(out),
        ],
    );
    let eval = run(
        "ssv-train",
        &["eval", "--model", s(out), "--labeled", s(labeled), "--json"],
    );
    serde_json::from_slice(&eval.stdout).unwrap()
}

/// Mean absolute error, per angle, of always answering the calibration images' mean angle,
/// over the images `eval` scores (those not used for the calibration).
fn mean_predictor_mae(labeled: &Path, calibrated: &Path) -> [f64; 3] {
    let info = run("ssv-infer", &["info", "--json", s(calibrated)]);
    let info: Value = serde_json::from_slice(&info.stdout).unwrap();
    let used: Vec<String> = info["calibration"]["images"]
        .as_array()
        .expect("the calibration lists its images")
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let text = std::fs::read_to_string(labeled.join("labels.csv")).unwrap();
    let rows: Vec<(String, [f64; 3])> = text
        .lines()
        .skip(1)
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let angle = |i: usize| f[i].parse::<f64>().unwrap();
            (f[0].to_string(), [angle(1), angle(2), angle(3)])
        })
        .collect();
    let (fit, scored): (Vec<_>, Vec<_>) = rows.iter().partition(|(file, _)| used.contains(file));
    assert_eq!(fit.len(), 100);
    std::array::from_fn(|k| {
        let mean = fit.iter().map(|(_, a)| a[k]).sum::<f64>() / fit.len() as f64;
        scored.iter().map(|(_, a)| (a[k] - mean).abs()).sum::<f64>() / scored.len() as f64
    })
}

#[test]
fn synth_train_calibrate_eval_predict() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("heads");
    run(
        "ssv-train",
        &[
            "synth",
            "--category",
            "head",
            "--n",
            "400",
            "--size",
            "32",
            "--seed",
            "1",
            "--out",
            s(&data),
        ],
    );

    // SSV itself, briefly: its V goes through calibration, evaluation and prediction.
    let ssv = tmp.path().join("ssv");
    run(
        "ssv-train",
        &[
            "train",
            "--data",
            s(&data.join("images")),
            "--preset",
            "tiny",
            "--out",
            s(&ssv),
            "--steps",
            "10",
            "--batch-size",
            "4",
        ],
    );
    let ssv_report = calibrate_and_eval(
        &ssv.join("v-latest.safetensors"),
        &data,
        &tmp.path().join("ssv-cal.safetensors"),
    );
    assert_eq!(ssv_report["n"], 300);

    // The supervised V learns within seconds, so calibration has something to map.
    let sup = tmp.path().join("supervised");
    run(
        "ssv-train",
        &[
            "supervise",
            "--labeled",
            s(&data),
            "--preset",
            "tiny",
            "--out",
            s(&sup),
            "--steps",
            "800",
            "--lr",
            "2e-3",
        ],
    );
    let calibrated = tmp.path().join("sup-cal.safetensors");
    let report = calibrate_and_eval(&sup.join("v-latest.safetensors"), &data, &calibrated);
    assert_eq!(report["n"], 300);
    let mae = &report["mae_deg"];
    let baseline = mean_predictor_mae(&data, &calibrated);
    let ours = ["azimuth", "elevation", "tilt"].map(|k| mae[k].as_f64().unwrap());
    let (ours_mean, base_mean) = (
        ours.iter().sum::<f64>() / 3.0,
        baseline.iter().sum::<f64>() / 3.0,
    );
    assert!(
        ours_mean < 0.8 * base_mean,
        "calibrated MAE {ours:?} (mean {ours_mean:.2}) vs mean-angle predictor {baseline:?} \
         (mean {base_mean:.2})"
    );
    assert!((mae["mean"].as_f64().unwrap() - ours_mean).abs() < 1e-9);

    // ssv-infer reports the calibrated angles, and with overlays, pictures of them.
    let overlays = tmp.path().join("overlays");
    let predicted = run(
        "ssv-infer",
        &[
            "predict",
            "--model",
            s(&calibrated),
            "--overlay-dir",
            s(&overlays),
            s(&data.join("images/00000.png")),
            s(&data.join("images/00001.png")),
        ],
    );
    let lines: Vec<Value> = String::from_utf8(predicted.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for line in &lines {
        assert_ne!(line["azimuth_deg"], line["raw"]["azimuth_deg"], "{line}");
    }
    assert_eq!(std::fs::read_dir(&overlays).unwrap().count(), 2);
}
