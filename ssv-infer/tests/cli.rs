//! End-to-end tests of the `ssv-infer` binary: a tiny random-weight checkpoint written with
//! ssv_core (without and with a linear or rotation calibration), a folder of generated images
//! in many formats plus broken files, and checks of the JSON lines, CSV, exit codes, stderr
//! lines, overlays, the calibration applied to the raw angles, `info` and `bench`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::Device;
use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, Rgb, RgbImage, Rgba, RgbaImage};
use serde_json::Value;
use ssv_core::calibration::{CalibrationMap, LinearMap};
use ssv_core::shapes::{parameter_count, viewpoint_net_shapes};
use ssv_core::{Calibration, Checkpoint, ModelConfig, Viewpoint};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssv-infer"))
        .args(args)
        .output()
        .expect("ssv-infer runs")
}

fn code(out: &Output) -> i32 {
    out.status.code().expect("an exit code")
}

fn stdout(out: &Output) -> String {
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8(out.stderr.clone()).unwrap()
}

fn random_checkpoint(calibration: Option<Calibration>) -> Checkpoint {
    let mut ckpt =
        ssv_infer::cli::bench::random_checkpoint(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    ckpt.calibration = calibration;
    ckpt
}

/// The calibration of `Fixture::calibrated_model`: azimuth doubled and shifted by 5 degrees,
/// tilt negated.
fn linear_calibration() -> Calibration {
    Calibration {
        map: CalibrationMap::Linear {
            azimuth: LinearMap {
                slope: 2.0,
                intercept_deg: 5.0,
            },
            elevation: LinearMap::IDENTITY,
            tilt: LinearMap {
                slope: -1.0,
                intercept_deg: 0.0,
            },
        },
        images: vec!["fit.png".into()],
    }
}

/// A rotation calibration that moves every angle: `R_az(t) R_el(t)` with `cos t = 0.6` (entries
/// that are short decimals, so the JSON of `info` gives them back exactly).
fn rotation_calibration() -> Calibration {
    Calibration {
        map: CalibrationMap::Rotation {
            matrix: [[0.6, 0.64, 0.48], [0.0, 0.6, -0.8], [-0.8, 0.48, 0.36]],
        },
        images: vec!["images/00003.png".into(), "images/00007.png".into()],
    }
}

fn noise(w: u32, h: u32, seed: u32) -> RgbImage {
    let mut s = seed.wrapping_mul(2654435761) | 1;
    RgbImage::from_fn(w, h, |_, _| {
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 24) as u8
        };
        Rgb([next(), next(), next()])
    })
}

/// Valid images, in folder (sorted) order, with their sizes.
const GOOD: [(&str, u32, u32); 9] = [
    ("a_rgb.png", 40, 30),
    ("b_gray.png", 32, 32),
    ("c_rgba.png", 50, 50),
    ("d_16bit.png", 33, 47),
    ("e.jpg", 64, 48),
    ("f.bmp", 20, 20),
    ("g.gif", 36, 24),
    ("h.tiff", 32, 40),
    ("i.webp", 30, 30),
];
const BAD: [&str; 3] = ["corrupt.png", "text.jpg", "truncated.png"];

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    model: PathBuf,
    calibrated_model: PathBuf,
    images: PathBuf,
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let model = root.join("tiny.safetensors");
        random_checkpoint(None).save(&model).unwrap();
        let calibrated_model = root.join("calibrated.safetensors");
        random_checkpoint(Some(linear_calibration()))
            .save(&calibrated_model)
            .unwrap();

        let images = root.join("images");
        std::fs::create_dir_all(images.join("sub")).unwrap();
        for (i, (name, w, h)) in GOOD.iter().enumerate() {
            let rgb = noise(*w, *h, i as u32 + 1);
            let image = match *name {
                "b_gray.png" => DynamicImage::ImageLuma8(ImageBuffer::from_fn(*w, *h, |x, y| {
                    Luma([(x * 7 + y * 3) as u8])
                })),
                "c_rgba.png" => DynamicImage::ImageRgba8(RgbaImage::from_fn(*w, *h, |x, y| {
                    let p = rgb.get_pixel(x, y);
                    Rgba([p[0], p[1], p[2], (x * 5) as u8])
                })),
                "d_16bit.png" => DynamicImage::ImageRgb16(ImageBuffer::from_fn(*w, *h, |x, y| {
                    Rgb(rgb.get_pixel(x, y).0.map(|c| u16::from(c) * 257))
                })),
                _ => DynamicImage::ImageRgb8(rgb),
            };
            let format = ImageFormat::from_path(name).unwrap();
            image.save_with_format(images.join(name), format).unwrap();
        }
        DynamicImage::ImageRgb8(noise(32, 32, 99))
            .save(images.join("sub/nested.png"))
            .unwrap();
        let mut png = Vec::new();
        DynamicImage::ImageRgb8(noise(40, 40, 5))
            .write_to(&mut std::io::Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        std::fs::write(images.join("truncated.png"), &png[..png.len() / 2]).unwrap();
        let mut corrupt = png.clone();
        for b in &mut corrupt[60..300] {
            *b ^= 0x5a;
        }
        std::fs::write(images.join("corrupt.png"), corrupt).unwrap();
        std::fs::write(images.join("text.jpg"), "this is not a JPEG\n").unwrap();
        std::fs::write(
            images.join("notes.txt"),
            "ignored: not an image extension\n",
        )
        .unwrap();
        Self {
            _dir: dir,
            root,
            model,
            calibrated_model,
            images,
        }
    }

    fn path(&self, name: &str) -> String {
        self.images.join(name).display().to_string()
    }

    fn s(path: &Path) -> &str {
        path.to_str().unwrap()
    }
}

fn json_lines(out: &Output) -> Vec<Value> {
    stdout(out)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object().unwrap().keys().cloned().collect()
}

fn angles(v: &Value) -> [f64; 3] {
    ["azimuth_deg", "elevation_deg", "tilt_deg"]
        .map(|k| v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}")))
}

fn assert_angles_valid(v: &Value) {
    for a in angles(v) {
        assert!(a.is_finite() && (-180.0..=180.0).contains(&a), "{v}");
    }
}

#[test]
fn a_folder_gives_one_json_line_per_image_in_order_and_one_error_line_per_broken_file() {
    let fx = Fixture::new();
    let out = run(&[
        "predict",
        "--model",
        Fixture::s(&fx.model),
        Fixture::s(&fx.images),
    ]);
    assert_eq!(code(&out), 1, "{}", stderr(&out));
    let lines = json_lines(&out);
    let paths: Vec<&str> = lines.iter().map(|l| l["path"].as_str().unwrap()).collect();
    let expected: Vec<String> = GOOD.iter().map(|(n, _, _)| fx.path(n)).collect();
    assert_eq!(paths, expected);
    let top_keys = ["path", "azimuth_deg", "elevation_deg", "tilt_deg", "raw"]
        .map(String::from)
        .into();
    let raw_keys = ["azimuth_deg", "elevation_deg", "tilt_deg"]
        .map(String::from)
        .into();
    for line in &lines {
        assert_eq!(keys(line), top_keys);
        assert_eq!(keys(&line["raw"]), raw_keys);
        assert_angles_valid(line);
        assert_eq!(
            angles(line),
            angles(&line["raw"]),
            "no calibration: top level = raw"
        );
    }
    // different images, different angles
    let distinct: BTreeSet<String> = lines.iter().map(|l| l["azimuth_deg"].to_string()).collect();
    assert!(distinct.len() > 1);

    let err = stderr(&out);
    let err_lines: Vec<&str> = err.lines().collect();
    assert_eq!(err_lines.len(), BAD.len(), "{err}");
    for (line, name) in err_lines.iter().zip(BAD) {
        assert!(
            line.starts_with(&format!("error: {}: ", fx.path(name))),
            "{line}"
        );
    }
    assert!(err_lines[0].contains("corrupt or truncated"), "{err}");
    assert!(err_lines[1].contains("not an image"), "{err}");
    assert!(err_lines[2].contains("corrupt or truncated"), "{err}");
}

#[test]
fn batching_threads_and_recursion_do_not_change_results_or_order() {
    let fx = Fixture::new();
    let model = Fixture::s(&fx.model);
    let images = Fixture::s(&fx.images);
    let big = json_lines(&run(&["predict", "--model", model, "--recursive", images]));
    let small = json_lines(&run(&[
        "predict",
        "--model",
        model,
        "-r",
        "--batch-size",
        "2",
        "--threads",
        "1",
        images,
    ]));
    assert_eq!(big.len(), GOOD.len() + 1);
    assert_eq!(big.len(), small.len());
    let nested = fx.path("sub/nested.png");
    assert!(big.iter().any(|l| l["path"] == nested.as_str()));
    for (a, b) in big.iter().zip(&small) {
        assert_eq!(a["path"], b["path"]);
        for (x, y) in angles(a).iter().zip(angles(b)) {
            assert!((x - y).abs() < 1e-3, "{a} vs {b}");
        }
    }
}

#[test]
fn explicit_good_files_exit_0_and_calibration_is_reported_above_raw() {
    let fx = Fixture::new();
    let (a, e) = (fx.path("a_rgb.png"), fx.path("e.jpg"));
    let out = run(&[
        "predict",
        "-m",
        Fixture::s(&fx.calibrated_model),
        &e,
        &a,
        &e,
    ]);
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    assert!(stderr(&out).is_empty(), "{}", stderr(&out));
    let lines = json_lines(&out);
    let paths: Vec<&str> = lines.iter().map(|l| l["path"].as_str().unwrap()).collect();
    assert_eq!(
        paths,
        [e.as_str(), a.as_str(), e.as_str()],
        "command-line order, duplicates kept"
    );
    assert_eq!(lines[0], lines[2]);
    for line in &lines {
        let [ra, re, rt] = angles(&line["raw"]);
        let [ca, ce, ct] = angles(line);
        assert!(
            (ca - (2.0 * ra + 5.0)).abs() < 1e-9
                && (ce - re).abs() < 1e-9
                && (ct + rt).abs() < 1e-9,
            "{line}"
        );
    }
}

#[test]
fn csv_has_a_header_and_the_same_values_as_json() {
    let fx = Fixture::new();
    let model = Fixture::s(&fx.model);
    let files = [
        fx.path("a_rgb.png"),
        fx.path("c_rgba.png"),
        fx.path("text.jpg"),
    ];
    let mut args = vec!["predict", "--model", model, "--format", "csv"];
    args.extend(files.iter().map(String::as_str));
    let out = run(&args);
    assert_eq!(code(&out), 1);
    let text = stdout(&out);
    let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows[0],
        [
            "path",
            "azimuth_deg",
            "elevation_deg",
            "tilt_deg",
            "raw_azimuth_deg",
            "raw_elevation_deg",
            "raw_tilt_deg"
        ]
    );
    assert_eq!(rows.len(), 3);
    let mut json_args = args.clone();
    json_args.truncate(3);
    json_args.extend(files[..2].iter().map(String::as_str));
    let json = json_lines(&run(&json_args));
    for (row, line) in rows[1..].iter().zip(&json) {
        assert_eq!(row[0], line["path"].as_str().unwrap());
        let values: Vec<f64> = row[1..].iter().map(|v| v.parse().unwrap()).collect();
        let expected: Vec<f64> = angles(line)
            .into_iter()
            .chain(angles(&line["raw"]))
            .collect();
        // (serde_json's default float parsing may be one ulp off)
        for (v, e) in values.iter().zip(&expected) {
            assert!((v - e).abs() < 1e-9, "{values:?} vs {expected:?}");
        }
    }
    assert_eq!(stderr(&out).lines().count(), 1);
}

/// The decoding of docs/method.md, "Viewpoint representation and loss", in f64, from the
/// printed head outputs.
fn decode(head: &Value) -> f64 {
    let l: Vec<f64> = head["log_ccss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let s: Vec<f64> = head["sign_logits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!((l.len(), s.len()), (2, 4));
    let class = (0..4).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
    let cos = l[0].exp().sqrt() * if class >= 2 { -1.0 } else { 1.0 };
    let sin = l[1].exp().sqrt() * if class % 2 == 1 { -1.0 } else { 1.0 };
    sin.atan2(cos).to_degrees()
}

#[test]
fn head_outputs_are_complete_and_consistent_with_the_angles() {
    let fx = Fixture::new();
    let out = run(&[
        "predict",
        "--model",
        Fixture::s(&fx.model),
        "--with-head-outputs",
        &fx.path("h.tiff"),
        &fx.path("g.gif"),
    ]);
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    for line in json_lines(&out) {
        let head = &line["head"];
        let expected: BTreeSet<String> = ["score", "style", "azimuth", "elevation", "tilt"]
            .map(String::from)
            .into();
        assert_eq!(keys(head), expected);
        assert!(head["score"].as_f64().unwrap().is_finite());
        assert_eq!(head["style"].as_array().unwrap().len(), 16);
        let raw = angles(&line["raw"]);
        for (angle, name) in raw.iter().zip(["azimuth", "elevation", "tilt"]) {
            assert!((angle - decode(&head[name])).abs() < 1e-3, "{name}: {line}");
        }
    }
    // CSV with head outputs: one column per value
    let out = run(&[
        "predict",
        "--model",
        Fixture::s(&fx.model),
        "--format",
        "csv",
        "--with-head-outputs",
        &fx.path("h.tiff"),
    ]);
    let text = stdout(&out);
    let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows[0].len(), 7 + 1 + 16 + 3 * 6);
    assert_eq!(rows[1].len(), rows[0].len());
    assert!(rows[1][1..]
        .iter()
        .all(|v| v.parse::<f64>().unwrap().is_finite()));
}

#[test]
fn usage_model_and_empty_input_errors_exit_2() {
    let fx = Fixture::new();
    let model = Fixture::s(&fx.model);
    let image = fx.path("a_rgb.png");
    // usage
    assert_eq!(code(&run(&["predict", "--model", model])), 2);
    assert_eq!(code(&run(&["predict", &image])), 2);
    assert_eq!(
        code(&run(&["predict", "--model", model, "--frobnicate", &image])),
        2
    );
    assert_eq!(
        code(&run(&[
            "predict",
            "--model",
            model,
            "--batch-size",
            "0",
            &image
        ])),
        2
    );
    assert_eq!(code(&run(&["bench", "--preset", "nope"])), 2);
    // models: missing, not safetensors
    let missing = fx.root.join("missing.safetensors");
    let out = run(&["predict", "--model", Fixture::s(&missing), &image]);
    assert_eq!(code(&out), 2);
    assert!(
        stderr(&out).starts_with("error: ") && stderr(&out).contains("missing.safetensors"),
        "{}",
        stderr(&out)
    );
    assert!(stdout(&out).is_empty());
    let out = run(&["predict", "--model", &image, &image]);
    assert_eq!(code(&out), 2);
    assert!(
        stderr(&out).contains("a_rgb.png") && stderr(&out).contains("not a valid safetensors"),
        "{}",
        stderr(&out)
    );
    let out = run(&["info", Fixture::s(&missing)]);
    assert_eq!(code(&out), 2);
    // no inputs: an empty folder
    let empty = fx.root.join("empty");
    std::fs::create_dir(&empty).unwrap();
    let out = run(&["predict", "--model", model, Fixture::s(&empty)]);
    assert_eq!(code(&out), 2);
    assert!(stderr(&out).contains("no images"), "{}", stderr(&out));
}

#[test]
fn a_missing_input_is_one_error_line_and_the_run_goes_on() {
    let fx = Fixture::new();
    let missing = fx.path("nope.png");
    let out = run(&[
        "predict",
        "--model",
        Fixture::s(&fx.model),
        &missing,
        &fx.path("f.bmp"),
    ]);
    assert_eq!(code(&out), 1);
    assert_eq!(json_lines(&out).len(), 1);
    let err = stderr(&out);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.starts_with(&format!("error: {missing}: ")), "{err}");
}

#[test]
fn overlays_are_written_at_original_size_with_the_axes_drawn() {
    let fx = Fixture::new();
    let out_dir = fx.root.join("overlays");
    let out = run(&[
        "predict",
        "--model",
        Fixture::s(&fx.model),
        "--recursive",
        "--overlay-dir",
        Fixture::s(&out_dir),
        Fixture::s(&fx.images),
    ]);
    assert_eq!(code(&out), 1);
    for (name, w, h) in GOOD.iter().copied().chain([("sub/nested.png", 32, 32)]) {
        let path = out_dir.join(name).with_extension("png");
        let overlay = image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgb8();
        assert_eq!(overlay.dimensions(), (w, h), "{name}");
        let has = |c: [u8; 3]| overlay.pixels().any(|p| p.0 == c);
        assert!(
            has([230, 25, 25]) || has([25, 200, 25]),
            "{name}: no axis drawn"
        );
    }
    let written = std::fs::read_dir(&out_dir).unwrap().count();
    assert_eq!(
        written,
        GOOD.len() + 1,
        "one file per good image and the sub folder"
    );
}

#[test]
fn info_prints_the_config_size_cost_and_calibration() {
    let fx = Fixture::new();
    // The positional form of --model is kept; --verbose adds the whole config.
    let out = run(&["info", "--verbose", Fixture::s(&fx.model)]);
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    let text = stdout(&out);
    let params = parameter_count(&viewpoint_net_shapes(&ModelConfig::tiny().v, "v").unwrap());
    for needle in [
        "origin:          ssv".to_string(),
        "preset:          tiny".into(),
        format!("parameters (V):  {params}"),
        "GMACs per image: 0.0024 (V at 32x32)".into(),
        "ignored tensors: 0".into(),
        "calibration:     none".into(),
        "\"block_channels\": [".into(),
    ] {
        assert!(text.contains(&needle), "{needle:?} not in\n{text}");
    }
    // the config is pretty JSON that parses back
    let config_json = &text[text.find("config:").unwrap() + "config:".len()..];
    let config: ModelConfig = serde_json::from_str(config_json.trim()).unwrap();
    assert_eq!(config.v, ModelConfig::tiny().v);

    let out = run(&["info", "--json", Fixture::s(&fx.calibrated_model)]);
    let info: Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    assert_eq!(info["origin"], "ssv");
    assert_eq!(info["parameters"], params);
    assert_eq!(info["ignored_tensors"], 0);
    assert_eq!(info["calibration"]["method"], "linear");
    assert!((info["gmacs_per_image"].as_f64().unwrap() - 0.002428464).abs() < 1e-12);
}

#[test]
fn bench_json_reports_a_consistent_line() {
    let out = run(&[
        "bench",
        "--preset",
        "tiny",
        "--batch-size",
        "2",
        "--seconds",
        "0.2",
        "--json",
    ]);
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    let text = stdout(&out);
    assert_eq!(text.lines().count(), 1, "{text}");
    let v: Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v["preset"], "tiny");
    assert_eq!(v["batch_size"], 2);
    for key in ["images_per_s", "ms_per_batch", "gmacs_per_image", "gflops"] {
        let x = v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"));
        assert!(x.is_finite() && x > 0.0, "{key}: {x}");
    }
    let ips = v["images_per_s"].as_f64().unwrap();
    let ms = v["ms_per_batch"].as_f64().unwrap();
    assert!((ips - 2.0 / (ms / 1e3)).abs() < 1e-6 * ips);
    // the table form
    let out = run(&["bench", "--preset", "tiny", "--seconds", "0"]);
    assert_eq!(code(&out), 0);
    assert!(stdout(&out).contains("images/s") && stdout(&out).contains("preprocessing excluded"));
}

/// What `ssv-train calibrate` stores, as ssv-infer reports it: `info` gives the calibration
/// back as written (method, map and the images it was fitted on), `predict` prints it applied
/// to V's raw angles, which it leaves as they are, and draws the overlays at the calibrated
/// angles.
#[test]
fn a_stored_calibration_is_reported_by_info_and_applied_by_predict_and_the_overlays() {
    let fx = Fixture::new();
    // One V, saved without a calibration and with a rotation one.
    let mut ckpt = random_checkpoint(None);
    let plain = fx.root.join("plain.safetensors");
    ckpt.save(&plain).unwrap();
    let rotation = rotation_calibration();
    ckpt.calibration = Some(rotation.clone());
    let rotated = fx.root.join("rotated.safetensors");
    ckpt.save(&rotated).unwrap();

    for (model, calibration, method) in [
        (&fx.calibrated_model, linear_calibration(), "linear"),
        (&rotated, rotation.clone(), "rotation"),
    ] {
        let out = run(&["info", "--json", Fixture::s(model)]);
        assert_eq!(code(&out), 0, "{}", stderr(&out));
        let info: Value = serde_json::from_str(stdout(&out).trim()).unwrap();
        assert_eq!(info["calibration"]["method"], method, "{info}");
        let reported: Calibration = serde_json::from_value(info["calibration"].clone())
            .unwrap_or_else(|e| panic!("no calibration in `info --json`: {e}: {info}"));
        assert_eq!(reported, calibration);
        // Short by default: the method, its map and how many images it was fitted on.
        let out = run(&["info", "--model", Fixture::s(model)]);
        assert_eq!(code(&out), 0, "{}", stderr(&out));
        let text = stdout(&out);
        assert!(
            text.contains(&format!("calibration:     {method}: ")),
            "{text}"
        );
        let fitted = format!("fitted on {} images", calibration.images.len());
        assert!(text.contains(&fitted), "{text}");
        assert!(!text.contains("config:"), "{text}");
        for image in &calibration.images {
            assert!(!text.contains(image.as_str()), "{image} in\n{text}");
        }
        // --verbose lists the images.
        let text = stdout(&run(&["info", "--model", Fixture::s(model), "--verbose"]));
        for image in &calibration.images {
            assert!(text.contains(image.as_str()), "{image} not in\n{text}");
        }
    }
    let out = run(&["info", "--json", Fixture::s(&plain)]);
    let info: Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    assert!(info["calibration"].is_null(), "{info}");

    let predict = |model: &Path, overlays: &Path| {
        let out = run(&[
            "predict",
            "--model",
            Fixture::s(model),
            "--overlay-dir",
            Fixture::s(overlays),
            Fixture::s(&fx.images),
        ]);
        assert_eq!(code(&out), 1, "the broken files: {}", stderr(&out));
        json_lines(&out)
    };
    let (plain_overlays, rotated_overlays) = (fx.root.join("plain"), fx.root.join("rotated"));
    let plain_lines = predict(&plain, &plain_overlays);
    let rotated_lines = predict(&rotated, &rotated_overlays);
    assert_eq!(plain_lines.len(), GOOD.len());
    assert_eq!(rotated_lines.len(), GOOD.len());
    for (p, r) in plain_lines.iter().zip(&rotated_lines) {
        assert_eq!(p["path"], r["path"]);
        let raw = angles(&r["raw"]);
        for (a, b) in angles(&p["raw"]).iter().zip(raw) {
            assert!(
                (a - b).abs() < 1e-9,
                "the same V, the same raw angles: {p} vs {r}"
            );
        }
        let want = rotation
            .apply(&Viewpoint::from_deg(raw[0], raw[1], raw[2]))
            .to_deg();
        let got = angles(r);
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() < 1e-9,
                "{r}: calibrated {got:?}, want {want:?}"
            );
        }
        assert!(
            got.iter().zip(raw).any(|(g, a)| (g - a).abs() > 1e-6),
            "calibrated, not raw: {r}"
        );
    }

    // The overlays show the calibrated angles: the same images, other axes.
    for (name, w, h) in GOOD {
        let file = Path::new(name).with_extension("png");
        let open = |dir: &Path| {
            image::open(dir.join(&file))
                .unwrap_or_else(|e| panic!("{}: {e}", dir.join(&file).display()))
                .to_rgb8()
        };
        let (p, r) = (open(&plain_overlays), open(&rotated_overlays));
        assert_eq!(r.dimensions(), (w, h), "{name}");
        assert_ne!(
            p, r,
            "{name}: the overlay is not drawn at the calibrated angles"
        );
    }
}
