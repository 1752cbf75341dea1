//! End-to-end tests of `ssv-train calibrate`, `eval` and `baseline` on a generated labeled
//! folder (noise images with made-up labels) and a V trained for two steps at the tiny preset:
//! the calibration lands in the checkpoint (as the ssv-infer library loads it), the library's
//! predictions are it applied to the raw angles, evaluation leaves the calibration images out,
//! the JSON has its documented shape, and bad labeled folders get clear errors.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use image::{Rgb, RgbImage};
use serde_json::Value;
use ssv_core::Calibration;
use ssv_infer::{inputs, pipeline, Predictor};

const TOTAL: usize = 40;
const N_CAL: usize = 12;

/// Runs `ssv-train`.
fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap_or_else(|e| panic!("ssv-train runs: {e}"))
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        stdout(&out),
        stderr(&out)
    );
    out
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `TOTAL` noise images (splitmix64, so reproducible) with made-up head-like labels.
fn labeled_folder(dir: &Path) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let mut state = 0x5EED_u64;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) as u8
    };
    let mut labels = String::from("file,azimuth_deg,elevation_deg,tilt_deg\n");
    for i in 0..TOTAL {
        let file = format!("images/{i:05}.png");
        RgbImage::from_fn(32, 32, |_, _| Rgb([next(), next(), next()]))
            .save(dir.join(&file))
            .unwrap();
        let k = i as f64;
        labels.push_str(&format!(
            "{file},{},{},{}\n",
            -78.0 + 4.0 * k,
            35.0 - 1.75 * k,
            (k * 0.7).sin() * 30.0
        ));
    }
    std::fs::write(dir.join("labels.csv"), labels).unwrap();
}

/// A V trained for two steps on the folder's images.
fn trained_v(tmp: &Path, images: &Path) -> PathBuf {
    let out = tmp.join("run");
    ok(run(&[
        "train",
        "--data",
        s(images),
        "--preset",
        "tiny",
        "--out",
        s(&out),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--seed",
        "1",
        "--visuals-every",
        "100",
    ]));
    out.join("v-latest.safetensors")
}

fn calibrate(model: &Path, labeled: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "calibrate",
        "--model",
        s(model),
        "--labeled",
        s(labeled),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// `eval --json`'s report and stderr, after checking the exit code: 0, or 1 when `some_fail`
/// (unreadable images skipped, as `ssv-infer predict` exits when some inputs fail).
fn eval_json_exiting(model: &Path, labeled: &Path, some_fail: bool) -> (Value, String) {
    let out = run(&[
        "eval",
        "--model",
        s(model),
        "--labeled",
        s(labeled),
        "--json",
    ]);
    let code = i32::from(some_fail);
    assert_eq!(out.status.code(), Some(code), "{}", stderr(&out));
    let text = stdout(&out);
    assert_eq!(text.lines().count(), 1, "exactly one JSON line: {text}");
    (serde_json::from_str(text.trim()).unwrap(), stderr(&out))
}

fn eval_json(model: &Path, labeled: &Path) -> (Value, String) {
    eval_json_exiting(model, labeled, false)
}

/// The keys and types of the eval / baseline JSON line.
fn assert_report_shape(v: &Value) {
    let obj = v.as_object().unwrap();
    let keys: HashSet<&str> = obj.keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        HashSet::from(["n", "mae_deg", "median_geodesic_deg", "acc_pi_6"]),
        "{v}"
    );
    let mae = v["mae_deg"].as_object().unwrap();
    let mae_keys: HashSet<&str> = mae.keys().map(String::as_str).collect();
    assert_eq!(
        mae_keys,
        HashSet::from(["azimuth", "elevation", "tilt", "mean"])
    );
    for key in ["azimuth", "elevation", "tilt", "mean"] {
        let x = mae[key].as_f64().unwrap();
        assert!((0.0..=180.0).contains(&x), "{key} {x}");
    }
    let mean = ["azimuth", "elevation", "tilt"]
        .iter()
        .map(|k| mae[*k].as_f64().unwrap())
        .sum::<f64>()
        / 3.0;
    assert!((mean - mae["mean"].as_f64().unwrap()).abs() < 1e-9);
    let g = v["median_geodesic_deg"].as_f64().unwrap();
    assert!((0.0..=180.0).contains(&g), "{g}");
    let acc = v["acc_pi_6"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&acc), "{acc}");
    assert!(v["n"].as_u64().is_some());
}

/// The calibration in `model`, as the ssv-infer library loads it.
fn calibration_of(model: &Path) -> Calibration {
    Predictor::load(model)
        .unwrap_or_else(|e| panic!("ssv-infer loads {model:?}: {e}"))
        .calibration()
        .cloned()
        .unwrap_or_else(|| panic!("no calibration in {model:?} for ssv-infer"))
}

/// The ssv-infer library's predictions on the images (all of the folder's, as `ssv-infer
/// predict` finds them): every calibrated angle is the calibration applied to raw.
fn assert_predict_applies(model: &Path, images: &Path, calibration: &Calibration) {
    let predictor = Predictor::load(model).unwrap();
    assert_eq!(predictor.calibration(), Some(calibration));
    let (inputs, unreadable) = inputs::collect(&[images.to_path_buf()], false);
    assert!(unreadable.is_empty(), "{unreadable:?}");
    let predictions: Vec<_> = pipeline::predict_files(&predictor, &inputs, 16, false)
        .flatten()
        .zip(&inputs)
        .map(|(outcome, input)| {
            outcome
                .unwrap_or_else(|e| panic!("{}: {e}", input.path.display()))
                .prediction
        })
        .collect();
    assert_eq!(predictions.len(), TOTAL);
    for (p, input) in predictions.iter().zip(&inputs) {
        assert!(
            p.calibrated.is_some(),
            "{}: not calibrated",
            input.path.display()
        );
        let want = calibration.apply(&p.raw).to_deg();
        let got = p.viewpoint().to_deg();
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() < 1e-9,
                "{}: calibrated {got:?}, want {want:?}",
                input.path.display()
            );
        }
    }
}

#[test]
fn calibrate_eval_predict_and_baseline() {
    let tmp = tempfile::tempdir().unwrap();
    let labeled = tmp.path().join("labeled");
    labeled_folder(&labeled);
    let images = labeled.join("images");
    let v = trained_v(tmp.path(), &images);
    let n_cal = N_CAL.to_string();

    // An uncalibrated model is scored on raw angles, with a warning, on every image.
    let (raw_report, raw_stderr) = eval_json(&v, &labeled);
    assert_report_shape(&raw_report);
    assert_eq!(raw_report["n"], TOTAL as u64);
    assert!(raw_stderr.contains("no calibration"), "{raw_stderr}");

    // Linear calibration: in the checkpoint, with the files it used.
    let cal = tmp.path().join("v-cal.safetensors");
    let out = ok(calibrate(
        &v,
        &labeled,
        &cal,
        &["--n", &n_cal, "--seed", "3"],
    ));
    assert!(stdout(&out).contains("calibrated"), "{}", stdout(&out));
    let linear = calibration_of(&cal);
    let json = serde_json::to_value(&linear).unwrap();
    assert_eq!(json["method"], "linear");
    assert_eq!(linear.images.len(), N_CAL);
    let names: HashSet<&String> = linear.images.iter().collect();
    assert_eq!(names.len(), N_CAL, "distinct images");
    assert!(linear
        .images
        .iter()
        .all(|f| f.starts_with("images/") && labeled.join(f).is_file()));

    // The same seed draws the same images (and fits the same map); another seed others.
    let again = tmp.path().join("again.safetensors");
    ok(calibrate(
        &v,
        &labeled,
        &again,
        &["--n", &n_cal, "--seed", "3"],
    ));
    assert_eq!(calibration_of(&again), linear);
    let other = tmp.path().join("other.safetensors");
    ok(calibrate(
        &v,
        &labeled,
        &other,
        &["--n", &n_cal, "--seed", "4"],
    ));
    assert_ne!(calibration_of(&other).images, linear.images);

    // ssv-infer applies the calibration to V's raw angles.
    assert_predict_applies(&cal, &images, &linear);

    // Eval leaves the calibration images out.
    let (report, eval_stderr) = eval_json(&cal, &labeled);
    assert_report_shape(&report);
    assert_eq!(report["n"], (TOTAL - N_CAL) as u64, "{report}");
    assert!(!eval_stderr.contains("no calibration"), "{eval_stderr}");
    assert!(
        eval_stderr.contains(&format!("{N_CAL} calibration images excluded")),
        "{eval_stderr}"
    );
    // The table form names every metric.
    let table = stdout(&ok(run(&[
        "eval",
        "--model",
        s(&cal),
        "--labeled",
        s(&labeled),
    ])));
    for word in ["MAE azimuth", "MAE mean", "median geodesic", "Acc@pi/6"] {
        assert!(table.contains(word), "{table}");
    }

    // Rotation calibration: same checks.
    let rot = tmp.path().join("v-rot.safetensors");
    ok(calibrate(
        &v,
        &labeled,
        &rot,
        &["--n", &n_cal, "--seed", "3", "--method", "rotation"],
    ));
    let rotation = calibration_of(&rot);
    assert_eq!(
        serde_json::to_value(&rotation).unwrap()["method"],
        "rotation"
    );
    assert_eq!(rotation.images, linear.images, "the same seeded draw");
    assert_predict_applies(&rot, &images, &rotation);
    let (rot_report, _) = eval_json(&rot, &labeled);
    assert_report_shape(&rot_report);
    assert_eq!(rot_report["n"], (TOTAL - N_CAL) as u64);

    // The baseline: a fresh V by preset and seed, or a file; same draw, same JSON shape.
    for source in [
        vec!["--preset", "tiny", "--init-seed", "2"],
        vec!["--model", s(&v)],
    ] {
        let mut args = vec!["baseline", "--labeled", s(&labeled), "--n", &n_cal];
        args.extend(["--seed", "3", "--json"]);
        args.extend(source);
        let out = ok(run(&args));
        let text = stdout(&out);
        assert_eq!(text.lines().count(), 1, "{text}");
        let report: Value = serde_json::from_str(text.trim()).unwrap();
        assert_report_shape(&report);
        assert_eq!(report["n"], (TOTAL - N_CAL) as u64);
        assert!(stderr(&out).contains("lambda"), "{}", stderr(&out));
    }

    // An unreadable labeled image is skipped by name and not counted, and the exit code says so.
    let mut labels = std::fs::read_to_string(labeled.join("labels.csv")).unwrap();
    labels.push_str("images/broken.png,0,0,0\n");
    std::fs::write(labeled.join("labels.csv"), labels).unwrap();
    std::fs::write(images.join("broken.png"), b"not a png").unwrap();
    let (skipping, skip_stderr) = eval_json_exiting(&cal, &labeled, true);
    assert_eq!(skipping["n"], (TOTAL - N_CAL) as u64);
    assert!(
        skip_stderr.contains("broken.png") && skip_stderr.contains("1 unreadable skipped"),
        "{skip_stderr}"
    );
}

#[test]
fn bad_labeled_folders_get_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let labeled = tmp.path().join("labeled");
    labeled_folder(&labeled);
    // Any V will do: these fail before it is used (a fresh one keeps the test fast).
    let model = tmp.path().join("missing-model.safetensors");
    let fails = |args: &[&str], wants: &[&str]| {
        let out = run(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        let err = stderr(&out);
        assert!(!err.contains("panicked"), "{err}");
        for want in wants {
            assert!(err.contains(want), "{args:?}: {err:?} lacks {want:?}");
        }
    };

    // --n over the folder's size: the baseline needs no model file.
    fails(
        &[
            "baseline",
            "--preset",
            "tiny",
            "--labeled",
            s(&labeled),
            "--n",
            "100",
        ],
        &["labels.csv", "100 images asked for, but it lists only 40"],
    );
    // --n equal to the folder's size leaves the baseline nothing to score.
    fails(
        &[
            "baseline",
            "--preset",
            "tiny",
            "--labeled",
            s(&labeled),
            "--n",
            "40",
        ],
        &["none is left to score"],
    );

    // No labels.csv.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    for cmd in [
        vec!["eval", "--model", s(&model), "--labeled", s(&empty)],
        vec![
            "calibrate",
            "--model",
            s(&model),
            "--labeled",
            s(&empty),
            "--out",
            s(&model),
        ],
    ] {
        fails(&cmd, &["labels.csv", "cannot read the labels"]);
    }

    // A label naming a missing image, and a bad number: the line is named.
    let mut labels = std::fs::read_to_string(labeled.join("labels.csv")).unwrap();
    labels.push_str("images/gone.png,1,2,3\n");
    std::fs::write(labeled.join("labels.csv"), &labels).unwrap();
    fails(
        &["eval", "--model", s(&model), "--labeled", s(&labeled)],
        &["labels.csv: line 42: image `images/gone.png` does not exist"],
    );
    let bad_number = labels.replace("images/gone.png,1,2,3", "images/00001.png,1,x,3");
    std::fs::write(labeled.join("labels.csv"), bad_number).unwrap();
    fails(
        &["eval", "--model", s(&model), "--labeled", s(&labeled)],
        &["line 42: elevation_deg `x` is not a finite number"],
    );
}
