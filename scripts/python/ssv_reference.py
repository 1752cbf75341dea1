"""An independent numpy implementation of the SSV viewpoint network V (inference semantics).

Written from `weights-format.md` (and docs/method.md, "Networks", and supplementary Table 4 of the paper), not
from the Rust code, so that `tests/tests/python_interop.rs` can check `ViewpointNet::predict`
against it. Everything is computed in float64 with direct-definition loops (a convolution is a
sum over its kernel taps), favouring clarity over speed: it is a reference, not a runtime.

Inference semantics: the minibatch-stddev channel is computed as for a batch of one (the
constant sqrt(1e-8) = 1e-4), so each image's outputs are independent of its batch mates.

Usage:
    ssv_reference.py predict CHECKPOINT IMAGES OUT
        IMAGES: a safetensors file holding `images` (B, 3, R, R) in [-1, 1];
        OUT: a safetensors file (float64) with `score` (B,), `style` (B, style_dim) and, per
        angle in azimuth/elevation/tilt, `<angle>.log_ccss` (B, 2), `<angle>.sign_logits` (B, 4).
    ssv_reference.py shapes CONFIGS_JSON OUT_JSON
        CONFIGS_JSON: a JSON list of ModelConfig objects; OUT_JSON: for each, the tensor names
        and shapes the format prescribes (`v.` and, if the config has `s`, `s.`).
"""

from __future__ import annotations

import json
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

ANGLES = ("azimuth", "elevation", "tilt")
LRELU_SLOPE = 0.2
IN_EPS = 1e-5
# sqrt(0 + 1e-8): the stddev of a batch of one.
STDDEV_CONSTANT = 1e-4


# ---------------------------------------------------------------------------------------------
# Names and shapes (weights-format.md, "Tensor names and shapes")


def v_shapes(v: dict, prefix: str = "v") -> dict[str, tuple[int, ...]]:
    """Every tensor of V for a VConfig dict, as the format prescribes."""
    shapes: dict[str, tuple[int, ...]] = {}

    def conv(name: str, out_c: int, in_c: int, k: int) -> None:
        shapes[f"{prefix}.{name}.weight"] = (out_c, in_c, k, k)
        shapes[f"{prefix}.{name}.bias"] = (out_c,)

    def linear(name: str, out_f: int, in_f: int) -> None:
        shapes[f"{prefix}.{name}.weight"] = (out_f, in_f)
        shapes[f"{prefix}.{name}.bias"] = (out_f,)

    conv("stem", v["stem_channels"], 3, 1)
    if v.get("skip_first_block", False):
        conv("stem_skip", v["block_channels"][0], 3, 1)
    in_c = v["stem_channels"]
    for i, c in enumerate(v["block_channels"]):
        conv(f"blocks.{i}.conv1", c, in_c, 3)
        conv(f"blocks.{i}.conv2", c, c, 3)
        in_c = c
    f = v["final_channels"]
    conv("final.conv1", f, in_c + 1, 3)
    conv("final.conv2", f, f, 4)
    linear("score", 1, f)
    linear("style", v["style_dim"], f)
    for angle in ANGLES:
        linear(f"{angle}.fc", v["head_channels"], f)
        linear(f"{angle}.log_ccss", 2, v["head_channels"])
        linear(f"{angle}.sign", 4, v["head_channels"])
    return shapes


def s_shapes(s: dict, prefix: str = "s") -> dict[str, tuple[int, ...]]:
    """Every tensor of S for an SConfig dict, as the format prescribes."""
    shapes: dict[str, tuple[int, ...]] = {}
    half = s["style_half"]

    def param(name: str, *shape: int) -> None:
        shapes[f"{prefix}.{name}"] = tuple(shape)

    def conv(name: str, out_c: int, in_c: int, k: int, dims: int) -> None:
        param(f"{name}.weight", out_c, in_c, *([k] * dims))
        param(f"{name}.bias", out_c)

    def adain(name: str, c: int) -> None:
        param(f"{name}.style.weight", 2 * c, half)
        param(f"{name}.style.bias", 2 * c)

    for i in range(s["mapping_layers"]):
        param(f"mapping.{i}.weight", half, half)
        param(f"mapping.{i}.bias", half)
    param("constant", 1, s["blocks3d"][0], 4, 4, 4)
    in_c = None
    for i, c in enumerate(s["blocks3d"]):
        if in_c is not None:
            conv(f"blocks3d.{i}.conv1", c, in_c, 3, 3)
        adain(f"blocks3d.{i}.adain1", c)
        conv(f"blocks3d.{i}.conv2", c, c, 3, 3)
        adain(f"blocks3d.{i}.adain2", c)
        in_c = c
    for i, c in enumerate(s["post_rotation"]):
        conv(f"post_rotation.{i}", c, in_c, 3, 3)
        in_c = c
    volume = 4 << (len(s["blocks3d"]) - 1)
    p = s["projection_channels"]
    conv("projection", p, in_c * volume, 1, 2)
    param("projection_slope", p)
    in_c = p
    for i, c in enumerate(s["blocks2d"]):
        conv(f"blocks2d.{i}.conv1", c, in_c, 3, 2)
        adain(f"blocks2d.{i}.adain1", c)
        conv(f"blocks2d.{i}.conv2", c, c, 3, 2)
        adain(f"blocks2d.{i}.adain2", c)
        in_c = c
    # With shading, S draws an albedo and a depth map, and its style's light shades them.
    shading = s.get("shading", False)
    conv("to_rgb", 4 if shading else 3, in_c, 1, 2)
    if shading:
        param("light.weight", 3, half)
        param("light.bias", 3)
    return shapes


# ---------------------------------------------------------------------------------------------
# Layers, float64, batch-first NCHW


def equal_conv2d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, padding: int) -> np.ndarray:
    """Stride-1 convolution with the equalized-lr scale sqrt(2 / (Cin * kh * kw))."""
    out_c, in_c, kh, kw = weight.shape
    w = weight * np.sqrt(2.0 / (in_c * kh * kw))
    xp = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    ho = xp.shape[2] - kh + 1
    wo = xp.shape[3] - kw + 1
    out = np.zeros((x.shape[0], out_c, ho, wo))
    for i in range(kh):
        for j in range(kw):
            tap = xp[:, :, i : i + ho, j : j + wo]
            out += np.einsum("oc,bchw->bohw", w[:, :, i, j], tap, optimize=True)
    return out + bias[None, :, None, None]


def equal_linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    return x @ (weight * np.sqrt(2.0 / weight.shape[1])).T + bias


def instance_norm(x: np.ndarray) -> np.ndarray:
    mean = x.mean(axis=(2, 3), keepdims=True)
    var = ((x - mean) ** 2).mean(axis=(2, 3), keepdims=True)
    return (x - mean) / np.sqrt(var + IN_EPS)


def leaky_relu(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, x, LRELU_SLOPE * x)


def downsample2x(x: np.ndarray) -> np.ndarray:
    b, c, h, w = x.shape
    return x.reshape(b, c, h // 2, 2, w // 2, 2).mean(axis=(3, 5))


def log_softmax(x: np.ndarray) -> np.ndarray:
    m = x.max(axis=-1, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(axis=-1, keepdims=True))


# ---------------------------------------------------------------------------------------------
# V


def predict_v(t: dict[str, np.ndarray], v: dict, images: np.ndarray) -> dict[str, np.ndarray]:
    """V's inference pass; `t` maps the checkpoint's names to arrays."""
    t = {k: np.asarray(a, dtype=np.float64) for k, a in t.items() if k.startswith("v.")}
    r = v["resolution"]
    if images.ndim != 4 or images.shape[1:] != (3, r, r):
        raise ValueError(f"V expects images (B, 3, {r}, {r}), got {images.shape}")

    def conv(name: str, x: np.ndarray, padding: int) -> np.ndarray:
        return equal_conv2d(x, t[f"v.{name}.weight"], t[f"v.{name}.bias"], padding)

    def linear(name: str, x: np.ndarray) -> np.ndarray:
        return equal_linear(x, t[f"v.{name}.weight"], t[f"v.{name}.bias"])

    x = images.astype(np.float64)
    first = 0
    if v.get("skip_first_block", False):
        # The released layout, literally: a second stem at full resolution, then the
        # downsample that would have followed block 0, then blocks 1.. .
        x = downsample2x(conv("stem_skip", x, 0))
        first = 1
    else:
        x = conv("stem", x, 0)
    for i in range(first, len(v["block_channels"])):
        x = leaky_relu(instance_norm(conv(f"blocks.{i}.conv1", x, 1)))
        x = leaky_relu(instance_norm(conv(f"blocks.{i}.conv2", x, 1)))
        x = downsample2x(x)
    b, _, h, w = x.shape
    x = np.concatenate([x, np.full((b, 1, h, w), STDDEV_CONSTANT)], axis=1)
    x = leaky_relu(instance_norm(conv("final.conv1", x, 1)))
    features = leaky_relu(conv("final.conv2", x, 0)).reshape(b, -1)

    out = {
        "score": linear("score", features)[:, 0],
        "style": linear("style", features),
    }
    for angle in ANGLES:
        hidden = np.maximum(linear(f"{angle}.fc", features), 0.0)
        out[f"{angle}.log_ccss"] = log_softmax(linear(f"{angle}.log_ccss", hidden))
        out[f"{angle}.sign_logits"] = linear(f"{angle}.sign", hidden)
    return out


def decode_angle(log_ccss: np.ndarray, sign_logits: np.ndarray) -> np.ndarray:
    """Angles (radians) from one head's outputs (B, 2) and (B, 4)."""
    p = np.exp(log_ccss)
    p = p / p.sum(axis=-1, keepdims=True)
    cls = sign_logits.argmax(axis=-1)
    cos = np.sqrt(p[:, 0]) * np.where(cls >= 2, -1.0, 1.0)
    sin = np.sqrt(p[:, 1]) * np.where(cls % 2 == 1, -1.0, 1.0)
    return np.arctan2(sin, cos)


def read_checkpoint(path: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    with safe_open(path, framework="numpy") as f:
        metadata = f.metadata() or {}
    return load_file(path), metadata


def main(argv: list[str]) -> int:
    if len(argv) == 4 and argv[0] == "predict":
        tensors, metadata = read_checkpoint(argv[1])
        config = json.loads(metadata["ssv.config"])
        images = load_file(argv[2])["images"]
        out = predict_v(tensors, config["v"], images)
        save_file({k: np.ascontiguousarray(a) for k, a in out.items()}, argv[3])
        return 0
    if len(argv) == 3 and argv[0] == "shapes":
        with open(argv[1]) as f:
            configs = json.load(f)
        tables = []
        for cfg in configs:
            table = v_shapes(cfg["v"])
            if cfg.get("s") is not None:
                table.update(s_shapes(cfg["s"]))
            tables.append({name: list(shape) for name, shape in table.items()})
        with open(argv[2], "w") as f:
            json.dump(tables, f)
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
