"""Python side of the checkpoint interop tests (`tests/tests/python_interop.rs`).

Usage:
    interop.py inspect CHECKPOINT OUT_JSON
        Reads CHECKPOINT twice, with a hand-written parser of the container as
        `weights-format.md` describes it and with the `safetensors` package, checks that both
        agree, and writes what it found: the metadata (the JSON values parsed), and per tensor
        its dtype, shape and the raw bits of every value (uint32 for F32).
    interop.py rewrite JOBS_JSON
        JOBS_JSON: a JSON list of {"src", "dst", "dtype": "f32" | "f16", "drop": [names],
        "calibration": string}; each job writes src's tensors to dst in that dtype with src's
        metadata, without the tensors named in "drop" (optional), and with `ssv.calibration`
        replaced by "calibration" (optional).
"""

from __future__ import annotations

import json
import struct
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

DTYPES = {"F32": (np.float32, 4), "F16": (np.float16, 2)}


def parse_container(data: bytes) -> tuple[dict[str, str], dict[str, dict]]:
    """The safetensors layout: u64 LE header size N, N bytes of JSON, then the data buffer."""
    if len(data) < 8:
        raise ValueError("shorter than the 8-byte header size")
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n].decode("utf-8"))
    buffer = data[8 + n :]
    metadata = header.pop("__metadata__", {}) or {}
    spans = []
    for name, info in header.items():
        if info["dtype"] not in DTYPES:
            raise ValueError(f"{name}: dtype {info['dtype']} is not one this parser reads")
        dtype, itemsize = DTYPES[info["dtype"]]
        start, end = info["data_offsets"]
        count = int(np.prod(info["shape"], dtype=np.int64))
        if end - start != count * itemsize:
            raise ValueError(f"{name}: {end - start} bytes for {count} values of {info['dtype']}")
        spans.append((start, end))
        info["array"] = np.frombuffer(buffer[start:end], dtype=dtype).reshape(info["shape"])
    spans.sort()
    covered = 0
    for start, end in spans:
        if start != covered:
            raise ValueError(f"data buffer has a gap or overlap at byte {start}")
        covered = end
    if covered != len(buffer):
        raise ValueError(f"data buffer is {len(buffer)} bytes, tensors cover {covered}")
    return metadata, header


def inspect(path: str, out_path: str) -> None:
    with open(path, "rb") as f:
        data = f.read()
    metadata, header = parse_container(data)
    with safe_open(path, framework="numpy") as f:
        if (f.metadata() or {}) != metadata:
            raise ValueError("safetensors package and hand parser disagree on metadata")
    package = load_file(path)
    if sorted(package) != sorted(header):
        raise ValueError("safetensors package and hand parser disagree on tensor names")
    tensors = {}
    for name, info in header.items():
        a = package[name]
        if not np.array_equal(a.view(np.uint8), info["array"].view(np.uint8)):
            raise ValueError(f"{name}: safetensors package and hand parser disagree on bytes")
        if a.dtype != np.float32:
            raise ValueError(f"{name}: written as {a.dtype}, the format writes F32")
        tensors[name] = {
            "dtype": info["dtype"],
            "shape": list(a.shape),
            "bits": a.reshape(-1).view(np.uint32).tolist(),
        }
    report = {
        "header_bytes": struct.unpack("<Q", data[:8])[0],
        "metadata": {
            k: json.loads(v) if k in ("ssv.config", "ssv.calibration") else v
            for k, v in metadata.items()
        },
        "tensors": tensors,
    }
    with open(out_path, "w") as f:
        json.dump(report, f)


def rewrite(job: dict) -> None:
    with safe_open(job["src"], framework="numpy") as f:
        metadata = dict(f.metadata() or {})
    tensors = load_file(job["src"])
    for name in job.get("drop", []):
        del tensors[name]
    if "calibration" in job:
        metadata["ssv.calibration"] = job["calibration"]
    dtype = {"f32": np.float32, "f16": np.float16}[job["dtype"]]
    save_file({k: a.astype(dtype) for k, a in tensors.items()}, job["dst"], metadata=metadata)


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "inspect":
        inspect(argv[1], argv[2])
        return 0
    if len(argv) == 2 and argv[0] == "rewrite":
        with open(argv[1]) as f:
            for job in json.load(f):
                rewrite(job)
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
