"""Checks an ONNX model written by `ssv-infer export` against `ssv-infer`'s own predictions.

    python3 scripts/python/onnx_check.py MODEL.onnx CASE.safetensors [--tol-deg 0.01]

CASE.safetensors holds `images` (N, 3, R, R) float32, V's input as `ssv_infer::preprocess`
prepares it, and `viewpoint_deg` / `raw_viewpoint_deg` (N, 3) float64, what `ssv-infer predict`
reported for the same images. The script runs onnx's checker (full check, with shape
inference), runs the model with ONNX Runtime on the CPU, and compares both angle outputs (an
angle difference is taken around the circle). It prints one JSON line and exits 1 when a check
fails.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort
from safetensors.numpy import load_file


def angle_error(a: np.ndarray, b: np.ndarray) -> float:
    d = np.abs((a - b + 180.0) % 360.0 - 180.0)
    return float(d.max()) if d.size else 0.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("case")
    parser.add_argument("--tol-deg", type=float, default=0.01)
    args = parser.parse_args()

    model = onnx.load(args.model)
    onnx.checker.check_model(model, full_check=True)
    metadata = {p.key: p.value for p in model.metadata_props}
    case = load_file(args.case)
    session = ort.InferenceSession(args.model, providers=["CPUExecutionProvider"])
    images = case["images"]
    # A model exported with a fixed batch takes exactly that many images per call.
    fixed = session.get_inputs()[0].shape[0]
    step = fixed if isinstance(fixed, int) else len(images)
    outputs = [
        session.run(["viewpoint_deg", "raw_viewpoint_deg"], {"images": images[i : i + step]})
        for i in range(0, len(images), step)
    ]
    viewpoint = np.concatenate([o[0] for o in outputs])
    raw = np.concatenate([o[1] for o in outputs])
    report = {
        "images": int(images.shape[0]),
        "batch": step,
        "opset": model.opset_import[0].version,
        "calibration": metadata.get("ssv.calibration", "missing"),
        "viewpoint_err_deg": angle_error(viewpoint.astype(np.float64), case["viewpoint_deg"]),
        "raw_err_deg": angle_error(raw.astype(np.float64), case["raw_viewpoint_deg"]),
        "metadata_keys": sorted(metadata),
    }
    ok = max(report["viewpoint_err_deg"], report["raw_err_deg"]) <= args.tol_deg
    report["ok"] = ok
    print(json.dumps(report))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
