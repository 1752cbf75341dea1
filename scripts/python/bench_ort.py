"""ONNX Runtime side-by-side bench of the viewpoint network V.

Builds the ONNX graph of V's inference pass for a preset (mirroring `ssv-core/src/config.rs`) or
a VConfig / ModelConfig JSON file, with random weights and the same math as
`ViewpointNet::predict` (`weights-format.md` section 7): Conv, 2x2 AveragePool for the x0.5
downsample, InstanceNormalization (eps 1e-5), LeakyRelu 0.2, the constant 1e-4 stddev channel,
Gemm heads, LogSoftmax. The equalized-lr scale is folded into the weights, as any deployment
would do. Runs it with ONNX Runtime on the CPU (2 intra-op threads by default, all graph
optimisations) and prints one JSON line per batch size: the median time per batch over the
repeats, images/s and GFLOP/s (2 x multiply-accumulates).

    pip install -r scripts/python/requirements-bench.txt
    python3 scripts/python/bench_ort.py --preset official --batch 1 16
    python3 scripts/python/bench_ort.py --config model_config.json --check

`--check` first compares ONNX Runtime's outputs with `ssv_reference.py` (float64 numpy) on the
same weights and stops if they differ by more than 1e-4 relative.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ssv_reference  # noqa: E402

# V's sizes of each preset in ssv-core/src/config.rs.
PAPER = {
    "resolution": 128,
    "stem_channels": 128,
    "block_channels": [256, 512, 512, 512, 512],
    "final_channels": 512,
    "head_channels": 256,
    "style_dim": 128,
    "skip_first_block": False,
}
PRESETS = {
    "paper": PAPER,
    "paper-car": {**PAPER, "style_dim": 200},
    "official": {**PAPER, "skip_first_block": True},
    "small": {
        "resolution": 64,
        "stem_channels": 32,
        "block_channels": [32, 64, 128, 256],
        "final_channels": 256,
        "head_channels": 128,
        "style_dim": 64,
        "skip_first_block": False,
    },
    "tiny": {
        "resolution": 32,
        "stem_channels": 8,
        "block_channels": [8, 16, 16],
        "final_channels": 16,
        "head_channels": 16,
        "style_dim": 16,
        "skip_first_block": False,
    },
}
OUTPUTS = ["score", "style"] + [
    f"{a}.{h}" for a in ssv_reference.ANGLES for h in ("log_ccss", "sign_logits")
]


def random_weights(v: dict, seed: int) -> dict[str, np.ndarray]:
    """N(0, 1) weights, as the format stores them, and small random biases."""
    rng = np.random.default_rng(seed)
    weights = {}
    for name, shape in ssv_reference.v_shapes(v).items():
        scale = 1.0 if name.endswith(".weight") else 0.1
        weights[name] = (scale * rng.standard_normal(shape)).astype(np.float32)
    return weights


def macs_per_image(v: dict) -> int:
    """Multiply-accumulates of one image through the graph `build_graph` makes."""
    side = v["resolution"]
    channels = v["block_channels"]
    if v.get("skip_first_block", False):
        side //= 2  # pooled before the stem
        in_c, channels = channels[0], channels[1:]
    else:
        in_c = v["stem_channels"]
    macs = 3 * in_c * side * side
    for c in channels:
        macs += 9 * side * side * (in_c * c + c * c)
        in_c = c
        side //= 2
    f, h = v["final_channels"], v["head_channels"]
    macs += 9 * 16 * (in_c + 1) * f + 16 * f * f
    macs += f * (1 + v["style_dim"]) + 3 * (f * h + h * (2 + 4))
    return macs


def graph_macs(model: onnx.ModelProto) -> int:
    """Multiply-accumulates of the graph's Conv and Gemm nodes, from inferred shapes."""
    model = onnx.shape_inference.infer_shapes(model)
    shapes = {
        vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim]
        for vi in [*model.graph.value_info, *model.graph.output]
    }
    shapes.update({t.name: list(t.dims) for t in model.graph.initializer})
    macs = 0
    for node in model.graph.node:
        if node.op_type in ("Conv", "Gemm"):
            w = shapes[node.input[1]]
            macs += int(np.prod(shapes[node.output[0]])) * int(np.prod(w[1:]))
    return macs


class GraphBuilder:
    """Collects nodes and initializers; names are made unique by a counter."""

    def __init__(self, weights: dict[str, np.ndarray]):
        self.weights = weights
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self.count = 0

    def fresh(self, stem: str) -> str:
        self.count += 1
        return f"{stem}_{self.count}"

    def constant(self, array: np.ndarray, name: str | None = None) -> str:
        name = name or self.fresh("const")
        self.initializers.append(numpy_helper.from_array(array, name))
        return name

    def node(self, op: str, inputs: list[str], output: str | None = None, **attrs) -> str:
        output = output or self.fresh(op.lower())
        self.nodes.append(helper.make_node(op, inputs, [output], **attrs))
        return output

    def scaled(self, name: str) -> tuple[str, str, tuple[int, ...]]:
        """A layer's weight with the equalized-lr scale folded in, and its bias."""
        w = self.weights[f"v.{name}.weight"]
        fan_in = int(np.prod(w.shape[1:]))
        w = (w * np.sqrt(2.0 / fan_in)).astype(np.float32)
        b = self.weights[f"v.{name}.bias"].astype(np.float32)
        return self.constant(w, f"{name}.weight"), self.constant(b, f"{name}.bias"), w.shape

    def conv(self, name: str, x: str, padding: int) -> str:
        w, b, shape = self.scaled(name)
        return self.node("Conv", [x, w, b], pads=[padding] * 4, kernel_shape=list(shape[2:]))

    def gemm(self, name: str, x: str, output: str | None = None) -> str:
        w, b, _ = self.scaled(name)
        return self.node("Gemm", [x, w, b], output, transB=1)

    def norm_act(self, x: str, channels: int) -> str:
        """InstanceNormalization (no affine: scale 1, bias 0) -> LeakyRelu 0.2."""
        ones = self.constant(np.ones(channels, np.float32))
        zeros = self.constant(np.zeros(channels, np.float32))
        x = self.node("InstanceNormalization", [x, ones, zeros], epsilon=1e-5)
        return self.node("LeakyRelu", [x], alpha=0.2)

    def down(self, x: str) -> str:
        return self.node("AveragePool", [x], kernel_shape=[2, 2], strides=[2, 2])


def build_graph(v: dict, weights: dict[str, np.ndarray], batch: int) -> onnx.ModelProto:
    g = GraphBuilder(weights)
    r = v["resolution"]

    def conv_norm_act(name: str, x: str) -> str:
        return g.norm_act(g.conv(name, x, 1), weights[f"v.{name}.bias"].shape[0])

    x = "images"
    first = 0
    if v.get("skip_first_block", False):
        # 1x1 conv and average pooling commute; pooling first is four times cheaper.
        x = g.conv("stem_skip", g.down(x), 0)
        first = 1
    else:
        x = g.conv("stem", x, 0)
    for i in range(first, len(v["block_channels"])):
        x = conv_norm_act(f"blocks.{i}.conv1", x)
        x = g.down(conv_norm_act(f"blocks.{i}.conv2", x))
    stddev = np.full((batch, 1, 4, 4), ssv_reference.STDDEV_CONSTANT, np.float32)
    x = g.node("Concat", [x, g.constant(stddev, "stddev")], axis=1)
    x = conv_norm_act("final.conv1", x)
    x = g.node("LeakyRelu", [g.conv("final.conv2", x, 0)], alpha=0.2)
    features = g.node("Flatten", [x], axis=1)
    axis1 = g.constant(np.array([1], np.int64), "axis1")
    g.node("Squeeze", [g.gemm("score", features), axis1], "score")
    g.gemm("style", features, "style")
    for angle in ssv_reference.ANGLES:
        hidden = g.node("Relu", [g.gemm(f"{angle}.fc", features)])
        g.node("LogSoftmax", [g.gemm(f"{angle}.log_ccss", hidden)], f"{angle}.log_ccss", axis=-1)
        g.gemm(f"{angle}.sign", hidden, f"{angle}.sign_logits")

    sizes = {"score": [], "style": [v["style_dim"]]}
    outputs = [
        helper.make_tensor_value_info(
            name, TensorProto.FLOAT, [batch, *sizes.get(name, [2 if "ccss" in name else 4])]
        )
        for name in OUTPUTS
    ]
    graph = helper.make_graph(
        g.nodes,
        "ssv_v",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [batch, 3, r, r])],
        outputs,
        g.initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    return model


def session(model: onnx.ModelProto, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(
        model.SerializeToString(), opts, providers=["CPUExecutionProvider"]
    )


def check(v: dict, weights: dict[str, np.ndarray], threads: int) -> dict:
    """Max error of ONNX Runtime vs the float64 numpy reference, relative to each output's size."""
    batch = 2
    images = np.random.default_rng(1).uniform(-1, 1, (batch, 3, v["resolution"], v["resolution"]))
    ours = session(build_graph(v, weights, batch), threads).run(
        OUTPUTS, {"images": images.astype(np.float32)}
    )
    reference = ssv_reference.predict_v(weights, v, images)
    errors = {
        name: float(np.abs(o - reference[name]).max() / np.abs(reference[name]).max())
        for name, o in zip(OUTPUTS, ours)
    }
    return {"check": "onnxruntime vs ssv_reference.py", "max_relative_error": errors}


def bench(v: dict, weights: dict, batch: int, threads: int, repeats: int, seconds: float) -> dict:
    model = build_graph(v, weights, batch)
    macs = macs_per_image(v)
    assert graph_macs(model) == batch * macs, (graph_macs(model), batch * macs)
    return timed(session(model, threads), OUTPUTS, v, batch, threads, repeats, seconds)


def timed(
    sess: ort.InferenceSession,
    outputs: list[str] | None,
    v: dict,
    batch: int,
    threads: int,
    repeats: int,
    seconds: float,
) -> dict:
    """Median time of `sess.run(outputs)` on a batch of random images, as `bench` reports it."""
    macs = macs_per_image(v)
    r = v["resolution"]
    images = np.random.default_rng(2).uniform(-1, 1, (batch, 3, r, r)).astype(np.float32)
    feed = {"images": images}
    # Warm-up: up to three runs, fewer for heavy batches.
    start = time.perf_counter()
    for _ in range(3):
        sess.run(outputs, feed)
        if time.perf_counter() - start > 2.0:
            break
    times = []
    cpu0, start = time.process_time(), time.perf_counter()
    while len(times) < max(repeats, 2) or time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        sess.run(outputs, feed)
        times.append(time.perf_counter() - t0)
    cpu_share = (time.process_time() - cpu0) / ((time.perf_counter() - start) * threads)
    median = statistics.median(times)
    deciles = statistics.quantiles(times, n=10)
    return {
        "runtime": f"onnxruntime {ort.__version__}",
        "batch": batch,
        "threads": threads,
        "repeats": len(times),
        "ms_per_batch": round(median * 1e3, 3),
        "ms_p10": round(deciles[0] * 1e3, 3),
        "ms_p90": round(deciles[-1] * 1e3, 3),
        "images_per_s": round(batch / median, 2),
        "gmacs_per_image": round(macs / 1e9, 4),
        "gflops": round(2 * macs * batch / median / 1e9, 1),
        # On a shared machine, how much of its `threads` cores the run got and how busy the
        # machine was: the numbers to judge the timings by.
        "cpu_share": round(cpu_share, 2),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--preset", choices=sorted(PRESETS), default="small")
    which.add_argument("--config", help="a VConfig or ModelConfig JSON file")
    which.add_argument(
        "--onnx", help="time this model file (`ssv-infer export`, dynamic batch) instead"
    )
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads (default 2)")
    ap.add_argument("--repeats", type=int, default=10, help="at least this many timed runs")
    ap.add_argument("--seconds", type=float, default=3.0, help="and at least this long")
    ap.add_argument("--check", action="store_true", help="compare with ssv_reference.py first")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    if args.onnx:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = args.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(args.onnx, opts, providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        v = json.loads(meta["ssv.v_config"])
        for batch in args.batch:
            result = timed(sess, None, v, batch, args.threads, args.repeats, args.seconds)
            print(json.dumps({"preset": meta["ssv.preset"], "model": args.onnx, **result}))
        return 0
    if args.config:
        config = json.loads(Path(args.config).read_text())
        v, name = config.get("v", config), config.get("preset", args.config)
    else:
        v, name = PRESETS[args.preset], args.preset
    weights = random_weights(v, args.seed)
    if args.check:
        result = check(v, weights, args.threads)
        print(json.dumps({"preset": name, **result}), flush=True)
        if max(result["max_relative_error"].values()) > 1e-4:
            return 1
    for batch in args.batch:
        result = bench(v, weights, batch, args.threads, args.repeats, args.seconds)
        print(json.dumps({"preset": name, **result}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
