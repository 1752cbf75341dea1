#!/usr/bin/env python3
"""Does a viewpoint model follow the viewpoint, or something else? Sets the raw predictions of
`ssv-infer predict --format csv` on a synthetic collection against its labels (labels.csv) and
its nuisance factors (factors.csv, written by `ssv-train synth`), by Pearson correlation.

    ssv-infer predict --model V.safetensors --format csv DIR/images > pred.csv
    python3 scripts/python/nuisance.py pred.csv DIR [--min 0.1]

Standard library only."""

import argparse
import csv
import math
import pathlib

ANGLES = ["azimuth", "elevation", "tilt"]


def correlation(a: list, b: list) -> float:
    n = len(a)
    ma, mb = sum(a) / n, sum(b) / n
    cov = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    va = sum((x - ma) ** 2 for x in a)
    vb = sum((y - mb) ** 2 for y in b)
    return cov / math.sqrt(va * vb) if va > 0 and vb > 0 else 0.0


def by_name(path: pathlib.Path) -> dict:
    with open(path, newline="") as f:
        return {pathlib.Path(r["file"]).name: r for r in csv.DictReader(f)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("predictions", type=pathlib.Path)
    parser.add_argument("collection", type=pathlib.Path)
    parser.add_argument("--min", type=float, default=0.0,
                        help="show only factors whose |correlation| reaches this")
    args = parser.parse_args()
    labels = by_name(args.collection / "labels.csv")
    factors = by_name(args.collection / "factors.csv")
    with open(args.predictions, newline="") as f:
        predictions = [r for r in csv.DictReader(f) if pathlib.Path(r["path"]).name in labels]
    if not predictions:
        raise SystemExit(f"no prediction names an image of {args.collection}/labels.csv")
    names = [pathlib.Path(r["path"]).name for r in predictions]
    columns = [c for c in next(iter(factors.values())) if c != "file"]
    print(f"{len(names)} images; correlation of each raw predicted angle with:")
    for angle in ANGLES:
        raw = [float(r[f"raw_{angle}_deg"]) for r in predictions]
        cells = [f"label {correlation(raw, [float(labels[n][f'{angle}_deg']) for n in names]):+.2f}"]
        for c in columns:
            r = correlation(raw, [float(factors[n][c]) for n in names])
            if abs(r) >= args.min:
                cells.append(f"{c} {r:+.2f}")
        print(f"{angle:>9}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
