#!/usr/bin/env bash
# Side-by-side inference bench behind the README's speed table: ssv-infer and ONNX Runtime
# (scripts/python/bench_ort.py, `pip install -r scripts/python/requirements-bench.txt`)
# alternating on the same graph, 6 s each, three rounds (paper, paper-car: one), then ssv-infer alone on
# the presets ONNX Runtime has no export for. One JSON line per measurement on stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p ssv-infer
bench() { ./target/release/ssv-infer bench --preset "$1" --batch-size "$2" --seconds 6 --threads 2 --json; }
for round in 1 2 3; do
  for cfg in "official 1" "official 16" "small 1" "small 16" "paper 1" "paper-car 1"; do
    set -- $cfg
    if [[ "$1" == paper* ]] && [ "$round" -gt 1 ]; then continue; fi
    bench "$1" "$2"
    python3 scripts/python/bench_ort.py --preset "$1" --batch "$2" --seconds 6
  done
done
for cfg in "tiny 1" "tiny 16" "mini 1" "mini 16"; do
  set -- $cfg
  bench "$1" "$2"
done
