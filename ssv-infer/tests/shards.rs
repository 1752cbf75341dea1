//! `predict --shard K/N` and `--skip-existing OUT` on a folder of generated images with the
//! bundled model: the shards' outputs, in order, are the unsharded output; a resumed run adds
//! exactly the missing records (after a cut-short last line too), in JSON lines and CSV.

use std::path::Path;
use std::process::{Command, Output};

use image::{Rgb, RgbImage};

const BIN: &str = env!("CARGO_BIN_EXE_ssv-infer");
const MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/heads-mini.safetensors");

/// Ten images, each alone in its batch (`--batch-size 1`), so that every run predicts it to the
/// same bits.
fn predict(dir: &Path, extra: &[&str]) -> Output {
    let out = Command::new(BIN)
        .args(["predict", "--batch-size", "1", "--model", MODEL])
        .args(extra)
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{extra:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stdout(out: &Output) -> String {
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn images() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for i in 0..10u8 {
        let img = RgbImage::from_fn(32, 32, |x, y| Rgb([i * 20, (x * 8) as u8, (y * 8) as u8]));
        img.save(dir.path().join(format!("img{i}.png"))).unwrap();
    }
    dir
}

#[test]
fn the_shards_in_order_are_the_unsharded_output() {
    let dir = images();
    let full = stdout(&predict(dir.path(), &[]));
    assert_eq!(full.lines().count(), 10);
    for n in [1, 3, 4, 12] {
        let joined: String = (1..=n)
            .map(|k| stdout(&predict(dir.path(), &["--shard", &format!("{k}/{n}")])))
            .collect();
        assert_eq!(joined, full, "{n} shards");
    }
    for bad in ["0/3", "4/3", "x"] {
        let out = Command::new(BIN)
            .args(["predict", "--model", MODEL, "--shard", bad])
            .arg(dir.path())
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad}");
    }
}

#[test]
fn a_resumed_run_adds_exactly_the_missing_records() {
    let dir = images();
    let out_dir = tempfile::tempdir().unwrap();
    for format in ["jsonl", "csv"] {
        let full = stdout(&predict(dir.path(), &["--format", format]));
        let lines: Vec<&str> = full.lines().collect();
        // An interrupted run: four records (after the CSV header), then half of the fifth.
        let kept = 4 + usize::from(format == "csv");
        let mut partial = lines[..kept].join("\n") + "\n";
        partial.push_str(&lines[kept][..lines[kept].len() / 2]);
        let out = out_dir.path().join(format!("out.{format}"));
        std::fs::write(&out, &partial).unwrap();

        let skip = ["--format", format, "--skip-existing", out.to_str().unwrap()];
        let resumed = predict(dir.path(), &skip);
        let stderr = String::from_utf8_lossy(&resumed.stderr);
        assert!(stderr.contains("incomplete"), "{stderr}");
        let added = stdout(&resumed);
        // A new line first, after the cut one; then the six missing records (the cut one
        // again), as the full run wrote them, and no second CSV header.
        assert!(added.starts_with('\n'), "{added}");
        let added_lines: Vec<&str> = added.lines().skip(1).collect();
        assert_eq!(added_lines, lines[kept..], "{format}");

        // Appended, the output is complete: a second resume has nothing left to do.
        std::fs::write(&out, partial + &added).unwrap();
        let again = predict(dir.path(), &skip);
        assert_eq!(stdout(&again), "", "{format}");
    }
}
