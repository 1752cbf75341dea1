#!/usr/bin/env python3
"""How often does S draw hair brighter than skin, against the collection? S's images have no
factors.csv, so a ridge regression from an image's 16x16 mean colours to `detail_luma -
object_luma` (hair minus skin brightness) is fitted on a synthetic collection's factors.csv,
checked on its test set, and applied to S's images (`ssv-train sample`). Given predictions of
S's images (`ssv-infer predict --format csv`), also counts the azimuth reversals among S's
heads turned at least --side degrees, split by the regression's verdict.

    python3 scripts/python/light_hair.py TRAIN TEST [--samples DIR[:PRED.csv]]... [--fit 3000]

Needs numpy; reads 8-bit RGB(A) PNGs without other libraries (slow, about 100 images/s)."""

import argparse
import csv
import pathlib
import struct
import zlib

import numpy as np

THRESHOLDS = (0.0, 0.1, 0.2, 0.3)


def paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def read_png(path: pathlib.Path) -> np.ndarray:
    data, i, idat = path.read_bytes(), 8, b""
    while i < len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        kind, chunk = data[i + 4:i + 8], data[i + 8:i + 8 + n]
        i += 12 + n
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", chunk[:10])
        elif kind == b"IDAT":
            idat += chunk
    if depth != 8 or colour not in (2, 6):
        raise SystemExit(f"{path}: only 8-bit RGB or RGBA PNGs are read here")
    ch = 3 if colour == 2 else 4
    raw, stride = zlib.decompress(idat), w * ch
    out = np.zeros((h, stride), np.int32)
    prev = [0] * stride
    for y in range(h):
        kind, line = raw[y * (stride + 1)], raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)]
        cur = [0] * stride
        for x in range(stride):
            a = cur[x - ch] if x >= ch else 0
            c = prev[x - ch] if x >= ch else 0
            predictor = (0, a, prev[x], (a + prev[x]) // 2, paeth(a, prev[x], c))[kind]
            cur[x] = (line[x] + predictor) & 255
        out[y], prev = cur, cur
    return out.reshape(h, w, ch)[:, :, :3].astype(np.float32) / 255


def features(path: pathlib.Path) -> np.ndarray:
    image = read_png(path)
    k = image.shape[0] // 16
    return image.reshape(16, k, 16, k, 3).mean((1, 3)).ravel()


def folder(root: pathlib.Path, n: int, with_factors: bool):
    rows = list(csv.DictReader(open(root / "labels.csv", newline="")))[:n]
    x = np.stack([features(root / r["file"]) for r in rows])
    if not with_factors:
        return x, None, rows
    factors = {r["file"]: r for r in csv.DictReader(open(root / "factors.csv", newline=""))}
    y = np.array([float(factors[r["file"]]["detail_luma"]) - float(factors[r["file"]]["object_luma"])
                  for r in rows])
    return x, y, rows


def shares(values: np.ndarray) -> str:
    return ", ".join(f"> {t:g}: {np.mean(values > t):.1%}" for t in THRESHOLDS)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("train", type=pathlib.Path)
    parser.add_argument("test", type=pathlib.Path)
    parser.add_argument("--samples", action="append", default=[])
    parser.add_argument("--fit", type=int, default=3000, help="training images to fit on")
    parser.add_argument("--side", type=float, default=25.0)
    args = parser.parse_args()

    x, y, _ = folder(args.train, args.fit, True)
    mean = x.mean(0)
    design = lambda f: np.c_[f - mean, np.ones(len(f))]
    a = design(x)
    weights = np.linalg.solve(a.T @ a + np.eye(a.shape[1]), a.T @ y)
    xt, yt, _ = folder(args.test, 1000, True)
    predicted = design(xt) @ weights
    print(f"{args.test}: correlation with the truth {np.corrcoef(predicted, yt)[0, 1]:.2f}, "
          f"sign right {np.mean((predicted > 0) == (yt > 0)):.1%}")
    print(f"  hair minus skin, true:      {shares(yt)}")
    print(f"  hair minus skin, predicted: {shares(predicted)}")
    for spec in args.samples:
        root, _, predictions = spec.partition(":")
        xs, _, rows = folder(pathlib.Path(root), 10**9, False)
        light = design(xs) @ weights
        print(f"{root} ({len(rows)} images), predicted: {shares(light)}")
        if predictions:
            by_name = {pathlib.Path(r["path"]).name: r for r in csv.DictReader(open(predictions))}
            truth = np.array([float(r["azimuth_deg"]) for r in rows])
            read = np.array([float(by_name[pathlib.Path(r["file"]).name]["azimuth_deg"]) for r in rows])
            turned = np.abs(truth) >= args.side
            reversed_ = turned & ((truth > 0) != (read > 0))
            for name, group in (("hair brighter", light > 0), ("hair darker", light <= 0)):
                print(f"  {name}: {group.sum()} images, {reversed_[group].sum()} of the "
                      f"{(group & turned).sum()} turned at least {args.side:g} degrees reversed")


if __name__ == "__main__":
    main()
