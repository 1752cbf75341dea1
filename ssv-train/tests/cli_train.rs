//! End-to-end tests of the `ssv-train` binary at the tiny preset on a generated folder:
//! the run folder's contents, finite metrics, exact resume, refusal to overwrite a run,
//! passing over a corrupt checkpoint, `critic`, refinement with `--init` and `strip`, a config
//! file over a recipe, clear errors, `presets`, `bench`, Ctrl-C and SIGKILL, and the exported V
//! predicting with the ssv-infer library.

use std::path::Path;
use std::process::{Command, Output};

use image::{Rgb, RgbImage};
use serde_json::Value;
use ssv_infer::{inputs, pipeline, Predictor};

fn ssv_train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("ssv-train runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// 16 images of coloured discs on a dark ground, plus one broken file.
fn image_folder(dir: &Path) {
    std::fs::create_dir_all(dir.join("nested")).unwrap();
    for i in 0..16u32 {
        let (cx, cy, r) = (
            12.0 + (i % 4) as f32 * 4.0,
            14.0 + (i / 4) as f32 * 3.0,
            8.0 + (i % 3) as f32 * 2.0,
        );
        let colour = Rgb([(60 + 12 * i) as u8, (200 - 9 * i) as u8, (40 + 5 * i) as u8]);
        let img = RgbImage::from_fn(40, 40, |x, y| {
            let (dx, dy) = (x as f32 - cx, y as f32 - cy);
            if dx * dx + dy * dy < r * r {
                colour
            } else {
                Rgb([20, 20, 30])
            }
        });
        let sub = if i % 5 == 0 { "nested/" } else { "" };
        img.save(dir.join(format!("{sub}{i}.png"))).unwrap();
    }
    std::fs::write(dir.join("broken.png"), b"not a png").unwrap();
}

fn train(data: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--preset",
        "tiny",
        "--out",
        out.to_str().unwrap(),
        "--batch-size",
        "4",
        "--checkpoint-every",
        "3",
        "--visuals-every",
        "3",
        "--seed",
        "11",
    ];
    args.extend_from_slice(extra);
    ssv_train(&args)
}

/// Each metrics line without its timings.
fn losses(run: &Path) -> Vec<Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            let map = v.as_object_mut().unwrap();
            map.remove("images_per_s");
            map.remove("seconds");
            v
        })
        .collect()
}

#[test]
fn train_resume_and_infer() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("images");
    image_folder(&data);

    // An uninterrupted run of 6 steps.
    let a = tmp.path().join("a");
    let out = train(&data, &a, &["--steps", "6"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("broken.png"),
        "the unreadable file is named: {}",
        stderr(&out)
    );
    for f in [
        "config.json",
        "ckpt-3.safetensors",
        "ckpt-6.safetensors",
        "v-latest.safetensors",
        "metrics.jsonl",
        "loss.png",
        "samples/0.png",
        "samples/3.png",
        "samples/6.png",
        "sweeps/6-azimuth.gif",
        "sweeps/6-elevation.gif",
        "sweeps/6-tilt.gif",
        "sweeps/6.png",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    // The still sheet: 3 angles x 4 styles rows of 16 frames, 32 px with 2 px gaps.
    let sheet = image::open(a.join("sweeps/6.png")).unwrap();
    assert_eq!(
        (sheet.width(), sheet.height()),
        (16 * 32 + 15 * 2, 12 * 32 + 11 * 2)
    );
    let metrics = losses(&a);
    assert_eq!(metrics.len(), 6);
    for (k, m) in metrics.iter().enumerate() {
        assert_eq!(m["step"], k as u64);
        for key in [
            "loss_v",
            "loss_s",
            "L_dis",
            "L_imc",
            "L_sym",
            "L_adv",
            "L_fc",
            "L_sv,pair.viewpoint",
        ] {
            let v = m[key]
                .as_f64()
                .unwrap_or_else(|| panic!("step {k}: {key} missing"));
            assert!(v.is_finite(), "step {k}: {key} = {v}");
        }
    }
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["model"]["preset"], "tiny");
    assert_eq!(config["train"]["batch_size"], 4);
    // Without --recipe or --config the run gets the faces recipe, every value recorded.
    assert_eq!(config["train"]["recipe"], "faces");
    assert_eq!(config["train"]["gradient_penalty_every"], 4);
    assert_eq!(config["train"]["adam"]["lr"], 2e-3);
    assert_eq!(config["train"]["adversarial"]["loss"], "wgan_gp");

    // The critic's overfitting check: a held-out folder that is the training folder itself
    // scores exactly as it does (r_v = 0); a V-only file is refused, named.
    let critic = ssv_train(&[
        "critic",
        "--model",
        a.join("ckpt-6.safetensors").to_str().unwrap(),
        "--train",
        data.to_str().unwrap(),
        "--held-out",
        data.to_str().unwrap(),
        "--n",
        "100",
        "--json",
    ]);
    assert!(critic.status.success(), "{}", stderr(&critic));
    let report: Value = serde_json::from_slice(&critic.stdout).unwrap();
    assert_eq!(report["step"], 6);
    assert_eq!(report["train"], report["held_out"]);
    assert_eq!(report["r_v"], 0.0);
    assert_eq!(report["synthetic"]["n"], 100);
    let v_only = ssv_train(&[
        "critic",
        "--model",
        a.join("v-latest.safetensors").to_str().unwrap(),
        "--train",
        data.to_str().unwrap(),
        "--held-out",
        data.to_str().unwrap(),
    ]);
    assert!(!v_only.status.success());
    assert!(
        stderr(&v_only).contains("v-latest.safetensors"),
        "{}",
        stderr(&v_only)
    );

    // A run folder with checkpoints is not overwritten.
    let again = train(&data, &a, &["--steps", "6"]);
    assert!(!again.status.success());
    assert!(stderr(&again).contains("--resume"), "{}", stderr(&again));

    // Stopped at 3 and resumed to 6: the same losses, step for step.
    let b = tmp.path().join("b");
    assert!(train(&data, &b, &["--steps", "3"]).status.success());
    let resumed = train(&data, &b, &["--steps", "6", "--resume"]);
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    assert_eq!(
        losses(&b),
        metrics,
        "resumed run differs from the uninterrupted one"
    );

    // A corrupt newer checkpoint is passed over with a warning.
    std::fs::write(b.join("ckpt-9.safetensors"), b"truncated").unwrap();
    let past_corrupt = train(&data, &b, &["--steps", "7", "--resume"]);
    assert!(past_corrupt.status.success(), "{}", stderr(&past_corrupt));
    assert!(
        stderr(&past_corrupt).contains("ckpt-9.safetensors"),
        "{}",
        stderr(&past_corrupt)
    );
    assert_eq!(losses(&b).len(), 7);
    assert!(
        b.join("ckpt-9.safetensors.invalid").is_file() && !b.join("ckpt-9.safetensors").exists()
    );

    // --resume on a folder without checkpoints starts afresh.
    let c = tmp.path().join("c");
    let fresh = train(&data, &c, &["--steps", "1", "--resume"]);
    assert!(fresh.status.success(), "{}", stderr(&fresh));
    assert!(c.join("ckpt-1.safetensors").is_file());

    // A checkpoint whose saved training config does not parse stops the resume, naming the
    // file, instead of going on with the default config.
    let d = tmp.path().join("d");
    std::fs::create_dir_all(&d).unwrap();
    let mut bytes = std::fs::read(a.join("ckpt-6.safetensors")).unwrap();
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let at = bytes[..header]
        .windows(10)
        .position(|w| w == b"batch_size")
        .expect("the saved config names batch_size");
    // Same length, so the file stays valid safetensors; the config gains an unknown field.
    bytes[at + 9] = b'X';
    std::fs::write(d.join("ckpt-6.safetensors"), &bytes).unwrap();
    let refused = train(&data, &d, &["--steps", "7", "--resume"]);
    assert!(!refused.status.success());
    let message = stderr(&refused);
    assert!(
        message.contains("ckpt-6.safetensors") && message.contains("batch_sizX"),
        "{message}"
    );
    assert!(!d.join("ckpt-7.safetensors").exists());

    // The exported V runs in ssv-infer (the broken file fails alone, the rest go on).
    predicts_finite_angles(&a.join("v-latest.safetensors"), &data, true, 1, 16);
}

/// The paper's refinement: a trained run continues on a second collection with `--init`, its
/// sizes taken from the checkpoint; a V-only file, which has no S to continue the game with, is
/// refused.
#[test]
fn refine_on_a_second_collection() {
    let tmp = tempfile::tempdir().unwrap();
    let discs = tmp.path().join("discs");
    image_folder(&discs);
    let a = tmp.path().join("a");
    let out = train(&discs, &a, &["--steps", "3"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let heads = tmp.path().join("heads");
    let out = ssv_train(&[
        "synth",
        "--category",
        "head",
        "--n",
        "12",
        "--size",
        "40",
        "--seed",
        "5",
        "--out",
        heads.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let images = heads.join("images");
    let refine = |init: &Path, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--init",
            init.to_str().unwrap(),
            "--data",
            images.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "3",
            "--batch-size",
            "4",
            "--checkpoint-every",
            "3",
            "--visuals-every",
            "3",
        ];
        args.extend_from_slice(extra);
        ssv_train(&args)
    };

    let v_only = a.join("v-latest.safetensors");
    let out = refine(&v_only, &tmp.path().join("r0"), &[]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let message = stderr(&out);
    assert!(
        message.contains("v-latest.safetensors") && message.contains("V only"),
        "{message}"
    );
    assert!(!tmp.path().join("r0/ckpt-3.safetensors").exists());
    let out = refine(
        &a.join("ckpt-3.safetensors"),
        &tmp.path().join("r1"),
        &["--preset", "small"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let message = stderr(&out);
    assert!(
        message.contains("ckpt-3.safetensors") && message.contains("other network sizes"),
        "{message}"
    );

    // The shipped form: the checkpoint without its optimiser state.
    let model = tmp.path().join("refinable.safetensors");
    let strip = |from: &Path| {
        ssv_train(&[
            "strip",
            "--model",
            from.to_str().unwrap(),
            "--out",
            model.to_str().unwrap(),
        ])
    };
    let out = strip(&v_only);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("v-latest.safetensors"),
        "{}",
        stderr(&out)
    );
    let out = strip(&a.join("ckpt-3.safetensors"));
    assert!(out.status.success(), "{}", stderr(&out));
    let size = |p: &Path| std::fs::metadata(p).unwrap().len();
    assert!(size(&model) < size(&a.join("ckpt-3.safetensors")));

    let r = tmp.path().join("r");
    let out = refine(&model, &r, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        config["model"]["preset"], "tiny",
        "sizes from the checkpoint"
    );
    let metrics = losses(&r);
    assert_eq!(metrics.len(), 3);
    assert_eq!(metrics[0]["step"], 0, "a refinement starts at step 0");
    for m in &metrics {
        for key in ["loss_v", "loss_s", "L_adv", "L_imc"] {
            let v = m[key].as_f64().unwrap();
            assert!(v.is_finite(), "{key} = {v}");
        }
    }
    predicts_finite_angles(&r.join("v-latest.safetensors"), &images, false, 0, 12);
}

/// The ssv-infer library loads `model` and predicts on the images in `dir` (and its sub-folders
/// if `recursive`) as `ssv-infer predict` does: `failed` files fail, `n` get a prediction, each
/// with a finite azimuth.
fn predicts_finite_angles(model: &Path, dir: &Path, recursive: bool, failed: usize, n: usize) {
    let predictor =
        Predictor::load(model).unwrap_or_else(|e| panic!("ssv-infer loads {model:?}: {e}"));
    let (inputs, unreadable) = inputs::collect(&[dir.to_path_buf()], recursive);
    assert!(unreadable.is_empty(), "{unreadable:?}");
    let (predicted, errors): (Vec<_>, Vec<_>) =
        pipeline::predict_files(&predictor, &inputs, 16, false)
            .flatten()
            .partition(Result::is_ok);
    assert_eq!(errors.len(), failed, "{errors:?}");
    assert_eq!(predicted.len(), n);
    assert!(predicted.into_iter().all(|p| p
        .unwrap()
        .prediction
        .viewpoint()
        .azimuth_deg()
        .is_finite()));
}

#[test]
fn bad_inputs_get_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("a.png"), b"garbage").unwrap();
    let out = train(&empty, &tmp.path().join("run"), &["--steps", "2"]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains(empty.to_str().unwrap()),
        "names the folder: {}",
        stderr(&out)
    );

    let cfg = tmp.path().join("bad.json");
    std::fs::write(&cfg, r#"{"batch": 3}"#).unwrap();
    let out = train(
        &empty,
        &tmp.path().join("run2"),
        &["--steps", "2", "--config", cfg.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("bad.json"), "{}", stderr(&out));
    let out = train(
        &empty,
        &tmp.path().join("run3"),
        &["--steps", "2", "--recipe", "fast"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("released"),
        "lists the recipes: {}",
        stderr(&out)
    );
}

#[test]
fn a_config_file_overrides_the_named_recipe() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    image_folder(&data);
    let cfg = tmp.path().join("game.json");
    std::fs::write(
        &cfg,
        r#"{"adversarial": {"loss": "logistic_r1", "augment": {"translation": 0.125}}}"#,
    )
    .unwrap();
    let run = tmp.path().join("run");
    let out = train(
        &data,
        &run,
        &[
            "--steps",
            "2",
            "--recipe",
            "released",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    let train = &config["train"];
    assert_eq!(train["recipe"], "released");
    assert_eq!(train["gradient_penalty_every"], 1, "the released value");
    assert_eq!(train["adversarial"]["loss"], "logistic_r1");
    assert_eq!(train["adversarial"]["augment"]["translation"], 0.125);
    assert_eq!(
        train["adversarial"]["augment"]["p"], 1.0,
        "unnamed members keep theirs"
    );
    let names: Vec<String> = losses(&run)[0]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert!(names.iter().any(|n| n == "L_dis.logistic"), "{names:?}");
    assert!(
        names.iter().any(|n| n == "L_dis.r1"),
        "step 0 computes R1: {names:?}"
    );
}

/// `ssv-train bench` at the tiny preset, batch 4, one repeat, with `extra` flags: its report.
fn bench_tiny(extra: &[&str]) -> Value {
    let mut args = vec![
        "bench",
        "--preset",
        "tiny",
        "--batch-size",
        "4",
        "--repeats",
        "1",
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = ssv_train(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn presets_and_bench() {
    let out = ssv_train(&["presets", "--json"]);
    assert!(out.status.success());
    let table: Value = serde_json::from_slice(&out.stdout).unwrap();
    for name in ["paper", "paper-car", "official", "small", "tiny"] {
        let p = &table[name];
        assert!(
            p["resolution"].as_u64().is_some() && p["s_gmacs"].as_f64().is_some(),
            "{name}: {p}"
        );
    }
    assert_eq!(table["paper-car"]["style_dim"], 200);
    assert!((table["official"]["v_gmacs"].as_f64().unwrap() - 20.88).abs() < 0.01);
    // The count `ssv-infer info` gives for the bundled mini-16 model's V.
    assert_eq!(table["mini-16"]["v_parameters"], 732_019);
    assert!(table["mini-16"]["s_parameters"].as_u64().unwrap() > 0);

    let report = bench_tiny(&[]);
    for part in [
        "iteration",
        "v_forward_backward",
        "gradient_penalty",
        "s_forward_backward",
        "s_step",
    ] {
        assert!(
            report[part]["median_s"].as_f64().is_some_and(|s| s > 0.0),
            "{part}: {report}"
        );
        assert!(
            report[part]["peak_mib"].as_f64().is_some_and(|m| m > 0.0),
            "{part}: {report}"
        );
    }
}

#[test]
fn bench_and_train_split_over_threads() {
    let report = bench_tiny(&["--threads", "2", "--only-iteration"]);
    assert_eq!(
        (report["parts"].as_u64(), report["threads"].as_u64()),
        (Some(2), Some(2))
    );
    assert!(report["iteration"]["median_s"].as_f64().unwrap() > 0.0);
    assert!(report.get("s_step").is_none(), "{report}");
    let out = ssv_train(&["bench", "--preset", "tiny", "--no-split"]);
    assert!(!out.status.success(), "--no-split needs --threads");

    // --paired: the split iteration against the whole one on one thread, pair by pair.
    let report = bench_tiny(&["--threads", "2", "--only-iteration", "--paired"]);
    let pairs = &report["against_one_thread"];
    assert_eq!(pairs["pairs"].as_u64(), Some(1), "{report}");
    for key in ["one_thread_median_s", "split_median_s", "speedup"] {
        assert!(
            pairs[key].as_f64().is_some_and(|v| v > 0.0),
            "{key}: {report}"
        );
    }
    assert_eq!(pairs["split_median_s"], report["iteration"]["median_s"]);
    let speedup =
        pairs["one_thread_median_s"].as_f64().unwrap() / pairs["split_median_s"].as_f64().unwrap();
    assert!(
        (pairs["speedup"].as_f64().unwrap() - speedup).abs() < 1e-9,
        "one pair: its own ratio"
    );
    for bad in [
        &["--paired"][..],
        &["--paired", "--threads", "1"],
        &["--paired", "--threads", "2", "--no-split"],
    ] {
        let out = ssv_train(&[&["bench", "--preset", "tiny"][..], bad].concat());
        assert!(!out.status.success(), "{bad:?} must be refused");
    }

    // The same run whole and in two parts: the same first losses, to rounding (later steps
    // follow Adam's first update, which rounding can move either way for a near-zero gradient).
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("images");
    image_folder(&data);
    let runs = [("one", "1"), ("two", "2")].map(|(name, threads)| {
        let run = tmp.path().join(name);
        let out = train(&data, &run, &["--steps", "3", "--threads", threads]);
        assert!(out.status.success(), "{}", stderr(&out));
        losses(&run)
    });
    assert_eq!((runs[0].len(), runs[1].len()), (3, 3));
    for key in ["loss_v", "loss_s"] {
        let (x, y) = (
            runs[0][0][key].as_f64().unwrap(),
            runs[1][0][key].as_f64().unwrap(),
        );
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "{key}: {x} vs {y}"
        );
    }
    let out = train(
        &data,
        &tmp.path().join("zero"),
        &["--steps", "1", "--threads", "0"],
    );
    assert!(!out.status.success());
}

/// Waits until the run has logged at least `lines` steps.
fn wait_for_steps(run: &Path, lines: usize) {
    let start = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(run.join("metrics.jsonl")).map_or(0, |s| s.lines().count());
        if n >= lines {
            return;
        }
        assert!(start.elapsed().as_secs() < 300, "the run made no progress");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

fn signal(child: &std::process::Child, name: &str) {
    let status = Command::new("kill")
        .args([name, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

#[test]
fn interrupt_saves_and_a_killed_run_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("images");
    image_folder(&data);
    let run = tmp.path().join("run");
    let args = |steps: &str| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_ssv-train"));
        cmd.args([
            "train",
            "--preset",
            "tiny",
            "--batch-size",
            "2",
            "--checkpoint-every",
            "1000",
            "--visuals-every",
            "1000",
            "--steps",
            steps,
            "--data",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
        cmd
    };

    // Ctrl-C: the current step finishes, a checkpoint is written, exit status 130.
    let child = args("100000").spawn().unwrap();
    wait_for_steps(&run, 2);
    signal(&child, "-INT");
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{}", stderr(&out));
    let logged = losses(&run).len() as u64;
    assert!(
        run.join(format!("ckpt-{logged}.safetensors")).is_file(),
        "{}",
        stderr(&out)
    );

    // SIGKILL at an arbitrary moment: whatever is on disk still resumes.
    let child = args("100000").arg("--resume").spawn().unwrap();
    wait_for_steps(&run, logged as usize + 2);
    signal(&child, "-KILL");
    let _ = child.wait_with_output().unwrap();
    let leftovers: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("ckpt-"))
        .collect();
    assert!(!leftovers.is_empty());
    let target = (logged + 1).to_string();
    let out = args(&target).arg("--resume").output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains(&format!("at step {logged}")),
        "{}",
        stderr(&out)
    );
    assert!(run.join(format!("ckpt-{target}.safetensors")).is_file());
}
