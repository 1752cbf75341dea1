#!/usr/bin/env python3
"""How much of the viewpoint a labeled folder shows at a coarse scale: for each folder (a
synthetic collection, or S's images written by `ssv-train sample`), the correlation of the
azimuth with the left-right brightness difference and with the horizontal centroid of what
differs from the border colour, the same for the elevation (top-bottom), and how well a ridge
regression from the 8x8 block-mean colours reads each angle (the correlation of its
predictions with the labels on the second half of the folder, fitted on the first half).

An S whose viewpoint is readable from coarse colour where the real collection's is not draws
the viewpoint in a code of its own (docs/results-domains.md).

    python3 scripts/python/coarse_cues.py DIR [DIR ...]

Needs numpy; reads the PNGs with light_hair.py's reader."""

import csv
import pathlib
import sys

import numpy as np

from light_hair import read_png

GRID = 8
RIDGE = 0.1


def load(folder: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    with open(folder / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    images = []
    for row in rows:
        image = read_png(folder / row["file"]).astype(np.float64)  # RGB in [0, 1]
        side = image.shape[0]
        if side % GRID or image.shape[1] != side:
            raise SystemExit(f"{folder / row['file']}: a square image of a multiple of {GRID} pixels is needed")
        images.append(image)
    angles = np.array([[float(r["azimuth_deg"]), float(r["elevation_deg"])] for r in rows])
    return np.stack(images), angles


def cues(images: np.ndarray, angles: np.ndarray) -> dict[str, float]:
    n, side = images.shape[0], images.shape[1]
    half = side // 2
    luma = images.mean(axis=3)
    left_right = luma[:, :, half:].mean(axis=(1, 2)) - luma[:, :, :half].mean(axis=(1, 2))
    top_bottom = luma[:, half:, :].mean(axis=(1, 2)) - luma[:, :half, :].mean(axis=(1, 2))
    border = np.concatenate(
        [images[:, 0], images[:, -1], images[:, :, 0], images[:, :, -1]], axis=1
    ).mean(axis=1)
    differs = np.abs(images - border[:, None, None, :]).sum(axis=3)
    at = np.arange(side) - (side - 1) / 2
    centroid_x = (differs * at[None, None, :]).sum(axis=(1, 2)) / differs.sum(axis=(1, 2))
    centroid_y = (differs * at[None, :, None]).sum(axis=(1, 2)) / differs.sum(axis=(1, 2))
    block = side // GRID
    coarse = images.reshape(n, GRID, block, GRID, block, 3).mean(axis=(2, 4)).reshape(n, -1)
    features = np.c_[coarse, np.ones(n)]
    fit = n // 2

    def ridge(y: np.ndarray) -> float:
        a = features[:fit]
        w = np.linalg.solve(a.T @ a + RIDGE * np.eye(a.shape[1]), a.T @ y[:fit])
        return float(np.corrcoef(features[fit:] @ w, y[fit:])[0, 1])

    corr = lambda u, v: float(np.corrcoef(u, v)[0, 1])
    az, el = angles[:, 0], angles[:, 1]
    return {
        "az~left-right": corr(az, left_right),
        "az~centroid-x": corr(az, centroid_x),
        "el~top-bottom": corr(el, top_bottom),
        "el~centroid-y": corr(el, centroid_y),
        "az read 8x8": ridge(az),
        "el read 8x8": ridge(el),
    }


def main(folders: list[str]) -> int:
    if not folders:
        print(__doc__)
        return 2
    names = None
    for folder in folders:
        values = cues(*load(pathlib.Path(folder)))
        if names is None:
            names = list(values)
            print("folder\t" + "\t".join(names))
        print(folder + "\t" + "\t".join(f"{values[k]:+.2f}" for k in names))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
