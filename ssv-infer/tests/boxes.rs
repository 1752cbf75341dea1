//! `predict --boxes FILE`: the bundled sample heads pasted into larger scenes and found by
//! their boxes predict as the tight crops do; each record carries its box and id; bad lines,
//! missing images and boxes outside their image are `error: FILE:LINE: reason` while the run
//! goes on; overlays outline the box.

use std::path::Path;
use std::process::{Command, Output};

use image::{Rgb, RgbImage};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_ssv-infer");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/heads-mini.safetensors");

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().unwrap()
}

fn records(out: &Output) -> Vec<Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn angles(record: &Value) -> [f64; 3] {
    ["azimuth_deg", "elevation_deg", "tilt_deg"].map(|k| record[k].as_f64().unwrap())
}

#[test]
fn pasted_heads_found_by_their_boxes_predict_as_their_tight_crops() {
    let dir = tempfile::tempdir().unwrap();
    let samples = Path::new(ROOT).join("assets/samples");
    // Each sample head (64 x 64) pasted into a 200 x 150 scene of flat green at (x, y).
    let places = [(10u32, 20u32), (120, 70), (60, 0)];
    let mut lines = vec!["path,x0,y0,x1,y1,id".to_string()];
    let mut tight = Vec::new();
    for (i, (x, y)) in places.iter().enumerate() {
        let sample = samples.join(format!("{i:05}.png"));
        let head = image::open(&sample).unwrap().to_rgb8();
        let mut scene = RgbImage::from_pixel(200, 150, Rgb([40, 160, 40]));
        image::imageops::replace(&mut scene, &head, i64::from(*x), i64::from(*y));
        scene
            .save(dir.path().join(format!("scene{i}.png")))
            .unwrap();
        lines.push(format!(
            "scene{i}.png,{x},{y},{},{},head-{i}",
            x + 64,
            y + 64
        ));
        tight.push(sample);
    }
    let file = dir.path().join("boxes.csv");
    std::fs::write(&file, lines.join("\n") + "\n").unwrap();

    // Each image alone in its batch, so that both runs compute it to the same bits.
    let args = vec!["predict", "--batch-size", "1", "--model", MODEL];
    let boxed = run(&[
        args.clone(),
        vec!["--margin", "0", "--boxes", file.to_str().unwrap()],
    ]
    .concat());
    assert!(
        boxed.status.success(),
        "{}",
        String::from_utf8_lossy(&boxed.stderr)
    );
    let tight_args: Vec<&str> = tight.iter().map(|p| p.to_str().unwrap()).collect();
    let plain = run(&[args, tight_args].concat());
    assert!(plain.status.success());
    let (boxed, plain) = (records(&boxed), records(&plain));
    assert_eq!(boxed.len(), 3);
    for (i, (b, p)) in boxed.iter().zip(&plain).enumerate() {
        assert_eq!(angles(b), angles(p), "head {i}");
        assert_eq!(b["id"], format!("head-{i}"));
        let (x, y) = places[i];
        let want: Vec<f64> = [x, y, x + 64, y + 64]
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let got: Vec<f64> = b["box"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(got, want);
    }
}

#[test]
fn bad_lines_missing_images_and_outside_boxes_are_named_by_line_and_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    RgbImage::from_pixel(80, 60, Rgb([120, 90, 60]))
        .save(dir.path().join("a.png"))
        .unwrap();
    let file = dir.path().join("boxes.jsonl");
    let lines = [
        r#"{"path":"a.png","x0":10,"y0":10,"x1":40,"y1":50,"id":7}"#,
        r#"{"path":"missing.png","x0":0,"y0":0,"x1":10,"y1":10}"#,
        r#"{"path":"a.png","x0":30,"y0":10,"x1":20,"y1":50}"#,
        r#"{"path":"a.png","x0":100,"y0":0,"x1":120,"y1":20}"#,
        r#"{"path":"a.png","x0":"left","y0":0,"x1":10,"y1":10}"#,
        r#"{"path":"a.png","x0":70,"y0":50,"x1":95,"y1":75}"#,
    ];
    std::fs::write(&file, lines.join("\n") + "\n").unwrap();
    let overlays = dir.path().join("overlays");
    let out = run(&[
        "predict",
        "--model",
        MODEL,
        "--boxes",
        file.to_str().unwrap(),
        "--overlay-dir",
        overlays.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let f = file.display();
    for (line, reason) in [
        (2, "missing.png"),
        (3, "needs x1 > x0"),
        (4, "lies outside the 80x60 image"),
        (5, "x0 `left` is not a number"),
    ] {
        let want = format!("error: {f}:{line}: ");
        let found = stderr
            .lines()
            .any(|l| l.starts_with(&want) && l.contains(reason));
        assert!(found, "no `{want}...{reason}` in\n{stderr}");
    }
    assert_eq!(
        stderr.lines().filter(|l| l.starts_with("error:")).count(),
        4,
        "{stderr}"
    );
    // Line 1 and line 6 (a box over the bottom-right corner: edge pixels fill the square).
    let records = records(&out);
    assert_eq!(records.len(), 2);
    assert_eq!(records[0]["id"], "7");
    assert!(records[1].get("id").is_none());
    for line in [1, 6] {
        let overlay = image::open(overlays.join(format!("a-line{line}.png"))).unwrap();
        assert_eq!((overlay.width(), overlay.height()), (80, 60));
    }
    // The box is outlined in white on the full image.
    let overlay = image::open(overlays.join("a-line1.png")).unwrap().to_rgb8();
    assert_eq!(overlay.get_pixel(10, 30).0, [255, 255, 255]);
}
