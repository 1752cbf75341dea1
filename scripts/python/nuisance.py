#!/usr/bin/env python3
"""Does a viewpoint model follow the viewpoint, or something else? Sets the raw predictions of
`ssv-infer predict --format csv` on a synthetic collection against its labels (labels.csv) and
its nuisance factors (factors.csv, written by `ssv-train synth`), by Pearson correlation.
Then the azimuth reversals: of the images at least --side degrees from azimuth 0, those whose
calibrated azimuth has the wrong sign (a head taken for its back: the face read on the wrong
side), split by whether the object's detail is brighter than its main colour (hair than skin),
and the azimuth error with and without them.

    ssv-infer predict --model V.safetensors --format csv DIR/images > pred.csv
    python3 scripts/python/nuisance.py pred.csv DIR [--min 0.1] [--side 25]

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
    parser.add_argument("--side", type=float, default=25.0,
                        help="count reversals among images at least this many degrees from azimuth 0")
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
    reversals(predictions, names, labels, factors, args.side)


def reversals(predictions: list, names: list, labels: dict, factors: dict, side: float) -> None:
    truth = [float(labels[n]["azimuth_deg"]) for n in names]
    predicted = [float(r["azimuth_deg"]) for r in predictions]
    brighter = [float(factors[n]["detail_luma"]) > float(factors[n]["object_luma"]) for n in names]
    turned = [abs(t) >= side for t in truth]
    reversed_ = [s and (t > 0) != (p > 0) for s, t, p in zip(turned, truth, predicted)]
    print(f"azimuth reversals (calibrated sign wrong, |azimuth| >= {side:g}):")
    for label, group in [("detail brighter than object", True), ("detail darker", False)]:
        members = [i for i, b in enumerate(brighter) if b == group and turned[i]]
        share = sum(brighter[i] == group for i in range(len(names))) / len(names)
        rate = sum(reversed_[i] for i in members) / len(members) if members else float("nan")
        print(f"  {label}: {share:.0%} of the images, {rate:.0%} of those turned reversed")
    errors = [abs(p - t) for p, t in zip(predicted, truth)]
    kept = [e for e, r in zip(errors, reversed_) if not r]
    print(f"  azimuth MAE {sum(errors) / len(errors):.1f}, "
          f"{sum(kept) / len(kept):.1f} without the {len(errors) - len(kept)} reversed")


if __name__ == "__main__":
    main()
