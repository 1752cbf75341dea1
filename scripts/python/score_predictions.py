#!/usr/bin/env python3
"""Scores `ssv-infer predict --format jsonl` output against a synthetic collection's labels.

    score_predictions.py --labels DIR/labels.csv PRED.jsonl [PRED.jsonl ...]

Each prediction is matched to the label whose `file` (e.g. `images/00012.png`) ends its path.
Prints one row per file: images scored, MAE of azimuth, elevation and tilt (the short way round
the circle, as `ssv-train eval` scores them) and their mean. `--framing DIR/boxes.csv --size S`
also prints the margin that a collection's own crops leave around its objects' tight boxes:
`S / max(w, h) - 1`, the crop `predict --boxes --margin` would reproduce.
"""

import argparse
import csv
import json
import sys

import numpy as np


def angle_error(a, b):
    d = np.mod(a - b, 360.0)
    return np.minimum(d, 360.0 - d)


def read_labels(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {
        r["file"]: (float(r["azimuth_deg"]), float(r["elevation_deg"]), float(r["tilt_deg"]))
        for r in rows
    }


def score(labels, predictions_path):
    predicted, truth = [], []
    with open(predictions_path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            record = json.loads(line)
            path = record["path"].replace("\\", "/")
            key = "/".join(path.split("/")[-2:])
            if key not in labels:
                sys.exit(f"{predictions_path}:{number}: no label for {record['path']}")
            predicted.append(
                (record["azimuth_deg"], record["elevation_deg"], record["tilt_deg"])
            )
            truth.append(labels[key])
    if not predicted:
        sys.exit(f"{predictions_path}: no predictions")
    errors = angle_error(np.array(predicted), np.array(truth))
    mae = errors.mean(axis=0)
    return len(predicted), mae


def framing(boxes_path, size):
    with open(boxes_path, newline="") as f:
        rows = list(csv.DictReader(f))
    sides = np.array(
        [max(float(r["x1"]) - float(r["x0"]), float(r["y1"]) - float(r["y0"])) for r in rows]
    )
    margins = size / sides - 1.0
    q = np.percentile(margins, [10, 50, 90])
    return len(rows), margins.mean(), q


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--labels", required=True, help="the collection's labels.csv")
    parser.add_argument("--framing", help="a collection of crops' boxes.csv")
    parser.add_argument("--size", type=float, help="with --framing: that collection's image side")
    parser.add_argument("predictions", nargs="*", help="predict's JSON lines")
    args = parser.parse_args()
    if args.framing:
        if not args.size:
            parser.error("--framing needs --size")
        n, mean, (p10, p50, p90) = framing(args.framing, args.size)
        print(
            f"framing of {args.framing} ({n} crops): margin mean {mean:.3f}, "
            f"median {p50:.3f}, 10-90% {p10:.3f}-{p90:.3f}"
        )
    labels = read_labels(args.labels)
    print("| predictions | n | MAE (az / el / tilt) |")
    print("|---|---|---|")
    for path in args.predictions:
        n, mae = score(labels, path)
        print(f"| {path} | {n} | **{mae.mean():.2f}** ({mae[0]:.1f} / {mae[1]:.1f} / {mae[2]:.1f}) |")


if __name__ == "__main__":
    main()
