//! The whole toolkit on a small synthetic collection, through the `ssv-train` binary: `synth`
//! renders labeled heads, `train` runs SSV on them, `supervise` trains V on the labels,
//! `calibrate` fits the linear map on 100 of them, `eval` scores the rest, and the ssv-infer
//! library loads the calibrated V and reports calibrated angles. A calibrated V must beat
//! predicting the mean angle.
//!
//! The calibration-beats-the-mean check uses the supervised V: at the tiny preset and a few
//! hundred steps, SSV's own V is still at the mean predictor's error (docs/performance.md),
//! which would make the assertion a coin toss.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;
use ssv_infer::preprocess::load_image;
use ssv_infer::Predictor;

/// Runs `ssv-train`, which must succeed.
fn run(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap_or_else(|e| panic!("ssv-train runs: {e}"));
    assert!(
        out.status.success(),
        "ssv-train {args:?}: exit {:?}\nstdout: {}\nstderr: {}",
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
    run(&[
        "calibrate",
        "--model",
        s(model),
        "--labeled",
        s(labeled),
        "--n",
        "100",
        "--out",
        s(out),
    ]);
    let eval = run(&["eval", "--model", s(out), "--labeled", s(labeled), "--json"]);
    serde_json::from_slice(&eval.stdout).unwrap()
}

/// Mean absolute error, per angle, of always answering the calibration images' mean angle,
/// over the images `eval` scores (those not used for the calibration).
fn mean_predictor_mae(labeled: &Path, calibrated: &Path) -> [f64; 3] {
    let used = Predictor::load(calibrated)
        .unwrap_or_else(|e| panic!("ssv-infer loads {calibrated:?}: {e}"))
        .calibration()
        .expect("the checkpoint has a calibration")
        .images
        .clone();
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
    run(&[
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
    ]);

    // SSV itself, briefly: its V goes through calibration, evaluation and prediction.
    let ssv = tmp.path().join("ssv");
    run(&[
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
    ]);
    let ssv_report = calibrate_and_eval(
        &ssv.join("v-latest.safetensors"),
        &data,
        &tmp.path().join("ssv-cal.safetensors"),
    );
    assert_eq!(ssv_report["n"], 300);

    // The supervised V learns within seconds, so calibration has something to map.
    let sup = tmp.path().join("supervised");
    run(&[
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
    ]);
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

    // The ssv-infer library reports the calibrated angles.
    let predictor = Predictor::load(&calibrated).unwrap();
    let images = ["images/00000.png", "images/00001.png"]
        .map(|f| load_image(data.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")));
    let predictions = predictor.predict_batch(&images).unwrap();
    assert_eq!(predictions.len(), 2);
    for p in &predictions {
        let calibrated = p.calibrated.expect("a calibrated prediction");
        assert_ne!(calibrated.azimuth_deg(), p.raw.azimuth_deg(), "{p:?}");
    }
}
