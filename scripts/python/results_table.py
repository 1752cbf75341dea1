#!/usr/bin/env python3
"""Writes docs/results.md (or docs/results-cars.md) from the outputs of scripts/reproduce.sh
(or scripts/reproduce-cars.sh); standard library only."""

import argparse
import csv
import json
import pathlib
import struct

ROWS = [
    ("baseline", "Frozen untrained V features + linear regression (100 images)"),
    ("no-imc-sym", "SSV without L_imc and L_sym"),
    ("no-imc", "SSV without L_imc"),
    ("full", "SSV-Full"),
    ("supervised", "Supervised V (upper bound)"),
]


def steps_of(run: pathlib.Path) -> int:
    metrics = run / "metrics.jsonl"
    if not metrics.exists():
        return 0
    return sum(1 for line in metrics.read_text().splitlines() if line.strip())


def safetensors_metadata(path: pathlib.Path) -> dict:
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        return json.loads(f.read(n)).get("__metadata__", {})


def mean_predictor(work: pathlib.Path) -> dict:
    """MAE of always answering the mean angle of the calibration images (SSV-Full's draw)."""
    calibration = json.loads(safetensors_metadata(work / "runs" / "full" / "v-cal.safetensors")["ssv.calibration"])
    used = set(calibration["images"])
    with open(work / "test" / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keys = ["azimuth", "elevation", "tilt"]
    fit = [r for r in rows if r["file"] in used]
    scored = [r for r in rows if r["file"] not in used]
    mae = {}
    for k in keys:
        mean = sum(float(r[f"{k}_deg"]) for r in fit) / len(fit)
        mae[k] = sum(abs(float(r[f"{k}_deg"]) - mean) for r in scored) / len(scored)
    mae["mean"] = sum(mae[k] for k in keys) / 3
    return {"n": len(scored), "mae_deg": mae}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", required=True, type=pathlib.Path)
    parser.add_argument("--minutes", required=True)
    parser.add_argument("--preset", required=True)
    parser.add_argument("--category", required=True)
    parser.add_argument("--methods", default=",".join(k for k, _ in ROWS),
                        help="comma-separated rows to report, from: " + ", ".join(k for k, _ in ROWS))
    parser.add_argument("--calibration", default="linear", choices=["linear", "rotation"])
    parser.add_argument("--script", default="scripts/reproduce.sh")
    parser.add_argument("--images", default="results", help="image folder, relative to docs/")
    args = parser.parse_args()
    work = args.work
    methods = args.methods.split(",")
    images = args.images

    out = []
    out.append(f"# Reproduction: the paper's Table 1 on synthetic {args.category}s\n")
    calibration = {
        "linear": "the per-angle linear map of SPEC section 6",
        "rotation": "the rotation alignment of SPEC section 6 (azimuth covers the full circle)",
    }[args.calibration]
    out.append(
        f"Written by `{args.script}` (numbers are measured, not edited). Every method "
        f"uses the `{args.preset}` preset's V; each trained method had {args.minutes} minutes "
        f"of wall time on this machine. Calibration: {calibration}, "
        "fitted on 100 randomly chosen test images; the scores are over the other test images.\n"
    )
    out.append("| Method | Azimuth | Elevation | Tilt | MAE | median geodesic | Acc@pi/6 | n | steps |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    if args.calibration == "linear":
        # The mean angle is a meaningful reference only where angles do not wrap around.
        try:
            m = mean_predictor(work)["mae_deg"]
            out.append(
                f"| Mean angle of the 100 calibration images (reference) | {m['azimuth']:.1f} "
                f"| {m['elevation']:.1f} | {m['tilt']:.1f} | **{m['mean']:.1f}** | - | - | 900 | - |"
            )
        except (OSError, KeyError, ValueError) as e:
            out.append(f"| Mean angle (could not compute: {e}) | - | - | - | - | - | - | - | - |")
    for key, label in ROWS:
        if key not in methods:
            continue
        path = work / "eval" / f"{key}.json"
        if not path.exists():
            out.append(f"| {label} | - | - | - | - | - | - | - | - |")
            continue
        r = json.loads(path.read_text())
        m = r["mae_deg"]
        steps = steps_of(work / "runs" / key) if key != "baseline" else "-"
        out.append(
            f"| {label} | {m['azimuth']:.1f} | {m['elevation']:.1f} | {m['tilt']:.1f} "
            f"| **{m['mean']:.1f}** | {r['median_geodesic_deg']:.1f} | {r['acc_pi_6']:.3f} "
            f"| {r['n']} | {steps} |"
        )
    out.append("\nErrors in degrees (MAE per angle and their mean).\n")

    out.append("## SSV-Full run\n")
    out.append("Samples of the moving-average S at the end of the run, and sweeps of one angle at a fixed style:\n")
    out.append(f"![samples]({images}/samples.png)\n")
    out.append(f"![azimuth]({images}/sweep-azimuth.gif) ![elevation]({images}/sweep-elevation.gif) "
               f"![tilt]({images}/sweep-tilt.gif)\n")
    out.append(f"All three sweeps as one sheet (a row per angle and style):\n\n![sweeps]({images}/sweeps.png)\n")
    out.append(f"![losses]({images}/loss.png)\n")

    out.append("## Commands and wall times\n")
    out.append("| command | wall s |")
    out.append("|---|---|")
    log = work / "commands.log"
    if log.exists():
        for line in log.read_text().splitlines():
            cmd, _, secs = line.rpartition("\t")
            out.append(f"| `{cmd}` | {secs} |")
    print("\n".join(out))


if __name__ == "__main__":
    main()
