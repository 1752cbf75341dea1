#!/usr/bin/env bash
# Measures `ssv-infer predict --boxes`'s --margin: renders 1,000 labeled heads twice, once as
# the training crops and once as scenes 2.5 times wider with each head placed at random, then
# scores the bundled model on the crops (the bound) and on the scenes through the heads' tight
# boxes at each margin. Domain B's heads, framed differently, are scored the same way.
# Usage: scripts/measure-margin.sh [WORK_DIR]   (default target/margin)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-target/margin}
model=ssv-infer/assets/heads-mini.safetensors
cargo build --release -q -p ssv-train -p ssv-infer
train=target/release/ssv-train
infer=target/release/ssv-infer
margins="0 0.1 0.2 0.25 0.3 0.4 0.5 0.75"
for domain in a b; do
  d=$work/$domain
  [ -f "$d/crops/labels.csv" ] ||
    $train synth --category head --domain $domain --n 1000 --size 64 --seed 31 --out "$d/crops"
  [ -f "$d/scenes/labels.csv" ] ||
    $train synth --category head --domain $domain --n 1000 --size 160 --frame 2.5 --seed 31 \
      --out "$d/scenes"
  $infer predict --model $model --format jsonl "$d/crops/images" > "$d/crops.jsonl"
  runs=("$d/crops.jsonl")
  for m in $margins; do
    $infer predict --model $model --format jsonl --boxes "$d/scenes/boxes.csv" --margin "$m" \
      > "$d/margin-$m.jsonl"
    runs+=("$d/margin-$m.jsonl")
  done
  echo "domain $domain"
  python3 scripts/python/score_predictions.py --labels "$d/crops/labels.csv" \
    --framing "$d/crops/boxes.csv" --size 64 "${runs[@]}"
done
