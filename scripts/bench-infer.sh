#!/usr/bin/env bash
# Side-by-side inference bench behind the README's speed table: ssv-infer and ONNX Runtime
# (scripts/python/bench_ort.py, `pip install -r scripts/python/requirements-bench.txt`) on the
# same graph, in short runs that alternate, the order reversed every round, so that a machine
# whose speed drifts slows both alike; then the median of the per-round ratios.
#
#   scripts/bench-infer.sh [PRESET BATCH ROUNDS SECONDS]...
#
# Default: the README's rows (official at batch 1 and 16, 6 rounds of 2 and 3 s; small at
# batch 1 and 16, 10 and 8 rounds of 1.5 s). PYTHON picks the interpreter with onnxruntime.
# Each run's JSON line goes to stdout, then one summary line per row.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p ssv-infer
py=${PYTHON:-python3}
if [ $# -eq 0 ]; then
  set -- official 1 6 2 official 16 6 3 small 1 10 1.5 small 16 8 1.5
fi
if (($# % 4 != 0)); then
  echo "usage: $0 [PRESET BATCH ROUNDS SECONDS]..." >&2
  exit 2
fi
log=$(mktemp)
trap 'rm -f "$log"' EXIT
while (($# >= 4)); do
  preset=$1 batch=$2 rounds=$3 secs=$4
  shift 4
  : >"$log"
  for ((r = 0; r < rounds; r++)); do
    order="ours ort"
    ((r % 2 == 1)) && order="ort ours"
    for which in $order; do
      if [ "$which" = ours ]; then
        line=$(./target/release/ssv-infer bench --preset "$preset" --batch-size "$batch" \
          --seconds "$secs" --threads 2 --json)
      else
        line=$("$py" scripts/python/bench_ort.py --preset "$preset" --batch "$batch" \
          --seconds "$secs" | tail -n 1)
      fi
      echo "$line"
      echo "$r $which $line" >>"$log"
    done
  done
  python3 - "$log" "$preset" "$batch" <<'PY'
import json, statistics, sys
rate = {}
for line in open(sys.argv[1]):
    r, which, record = line.split(" ", 2)
    rate[(int(r), which)] = json.loads(record)["images_per_s"]
rounds = sorted({r for r, _ in rate})
ours = [rate[(r, "ours")] for r in rounds]
ort = [rate[(r, "ort")] for r in rounds]
ratio = [a / b for a, b in zip(ours, ort)]
print(f"{sys.argv[2]} batch {sys.argv[3]}: ssv-infer {statistics.median(ours):.1f} img/s, "
      f"ONNX Runtime {statistics.median(ort):.1f}, ratio {statistics.median(ratio):.2f} "
      f"({min(ratio):.2f}-{max(ratio):.2f}), {len(rounds)} rounds")
PY
done
