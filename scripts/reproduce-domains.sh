#!/usr/bin/env bash
# The paper's cross-domain case (its Tables 1 and 2) on synthetic heads: labels from one
# collection (domain A, `synth --domain a`) against no labels on the target (domain B,
# `synth --domain b`, docs/synthetic-data.md), and SSV trained on A, then refined on B's own
# unlabeled images. Every row is tested on 1,000 labeled B images: calibrated on 100
# (`calibrate --seed 0`), scored on the other 900. Every trained row is trained once per seed.
#
#   scripts/reproduce-domains.sh [--seeds 0,1,2] [--jobs 2] [--steps 6000] [--refine-steps 2000]
#       [--supervised-steps N | --supervised-minutes M] [--work DIR] [--a-work DIR] [--b-work DIR]
#       [--report docs|none]
#
# The supervised V's budget is counted in images, as the SSV runs' is: --supervised-steps of
# `supervise`'s batch of 16, by default --steps / 2 (the images of an SSV run at batch 8).
#
# Rows (docs/results-domains.md):
#   supervised on A        A's supervised bound, trained on A's labels, tested on B
#   SSV-Full on B          trained on B's unlabeled images for --steps
#   SSV-Full on A          A's SSV-Full runs (--steps), not refined, tested on B
#   SSV-Full on A, refined on B
#                          `train --init` A's last checkpoint (V, S and S's moving average),
#                          then --refine-steps on B's unlabeled images, the same recipe
#   SSV-Full on B, the same total budget
#                          the B runs continued to --steps + --refine-steps
#   supervised on B        the in-domain bound, trained on B's labels
#   baseline, mean angle   a linear regressor on an untrained V's features; the mean of the 100
#
# The runs are those of scripts/reproduce.sh: A's in --a-work (default target/reproduce, shared
# with the main reproduction: SSV-Full and the supervised bound are reused when finished there),
# B's in --b-work (default target/reproduce-b, `reproduce.sh --domain b --data-seed 10`, so that
# B's collections are not A's viewpoints), the refinements in --work (default
# target/reproduce-domains). Like reproduce.sh it is resumable: a rerun skips finished runs,
# continues the others from their last checkpoint, and keeps the scores that exist.
# SSV_BIN=DIR uses DIR's ssv-train instead of building target/release.
set -euo pipefail

seeds=0,1,2
jobs=2
steps=6000
refine_steps=2000
supervised_minutes=
supervised_steps=
work=target/reproduce-domains
a_work=target/reproduce
b_work=target/reproduce-b
report_to=docs
every=1000
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --seeds) seeds=$2; shift 2 ;;
        --jobs) jobs=$2; shift 2 ;;
        --steps) steps=$2; shift 2 ;;
        --refine-steps) refine_steps=$2; shift 2 ;;
        --supervised-minutes) supervised_minutes=$2; shift 2 ;;
        --supervised-steps) supervised_steps=$2; shift 2 ;;
        --work) work=$2; shift 2 ;;
        --a-work) a_work=$2; shift 2 ;;
        --b-work) b_work=$2; shift 2 ;;
        --report) report_to=$2; shift 2 ;;
        # For trying the script at a small scale: passed on to both reproductions.
        --train-n|--test-n|--preset) extra+=("$1" "$2"); shift 2 ;;
        --checkpoint-every) every=$2; extra+=("$1" "$2"); shift 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
done
for n in "$jobs" "$steps" "$refine_steps"; do
    [[ $n =~ ^[1-9][0-9]*$ ]] || { echo "--jobs, --steps and --refine-steps must be positive integers, got $n" >&2; exit 2; }
done
[[ $seeds =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "--seeds must be like 0,1,2, got $seeds" >&2; exit 2; }
[[ $report_to == docs || $report_to == none ]] || { echo "--report must be docs or none, got $report_to" >&2; exit 2; }
[[ -z $supervised_minutes || -z $supervised_steps ]] \
    || { echo "give --supervised-steps or --supervised-minutes, not both" >&2; exit 2; }
if [[ -z $supervised_minutes && -z $supervised_steps ]]; then supervised_steps=$((steps / 2)); fi
if [[ -n $supervised_steps ]]; then
    supervised=(--supervised-steps "$supervised_steps")
else
    supervised=(--supervised-minutes "$supervised_minutes")
fi
IFS=, read -r -a seed_list <<< "$seeds"
total_steps=$((steps + refine_steps))

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
if [[ -z ${SSV_BIN:-} ]]; then
    cargo build --release -p ssv-train -p ssv-infer
    export SSV_BIN=target/release
fi
bin=$SSV_BIN
common=(--seeds "$seeds" --jobs "$jobs" "${supervised[@]}" --report none
    ${extra[@]+"${extra[@]}"})

# 1. Domain A: SSV-Full and the supervised bound (reused when finished), scored on A.
scripts/reproduce.sh --methods full,supervised --steps "$steps" --work "$a_work" \
    --data-work "$a_work" "${common[@]}"
# 2. Domain B: SSV-Full to the total budget (its checkpoint at --steps is the per-run row), the
# supervised bound on B's labels, the baseline, all scored on B.
scripts/reproduce.sh --domain b --data-seed 10 --methods full,supervised --steps "$total_steps" \
    --work "$b_work" --data-work "$b_work" "${common[@]}"

mkdir -p "$work/runs/refine" "$work/eval"
log=$work/commands.log
touch "$log"
cpu_model=$(grep -m1 'model name' /proc/cpuinfo | sed 's/^[^:]*: *//' || true)
if grep -qw avx512f /proc/cpuinfo; then cpu_isa=AVX-512; else cpu_isa="AVX2 only"; fi

# 3. The refinements: A's last checkpoint of each seed, --refine-steps on B's unlabeled images
# with B's SSV-Full config (the same recipe and ranges), --jobs at a time, resumable.
refine() {
    local k=$1 dir=$work/runs/refine/seed-$1
    local from
    from=$(ls "$a_work/runs/full/seed-$k"/ckpt-*.safetensors | sort -V | tail -1)
    mkdir -p "$dir"
    echo "from=$from steps=$refine_steps" > "$dir/settings.txt"
    # The first invocation starts from A's weights; a rerun continues its own checkpoint.
    local start_from=(--init "$from")
    if ls "$dir"/ckpt-*.safetensors > /dev/null 2>&1; then start_from=(--resume); fi
    local command=("$bin/ssv-train" train "${start_from[@]}" --data "$b_work/train/images"
        --out "$dir" --steps "$refine_steps" --seed "$k" --recipe faces
        --config "$b_work/configs/full.json" --checkpoint-every "$every" --keep 100
        --visuals-every "$every")
    local start=$SECONDS rc=0
    echo "+ ${command[*]} (log: $dir/log.txt)" >&2
    "${command[@]}" >> "$dir/log.txt" 2>&1 || rc=$?
    printf '%s\t%s\t%s\t%d\t%d\n' "$(date -u +%Y-%m-%dT%H:%M:%SZ)" "$cpu_model" "$cpu_isa" \
        $((SECONDS - start)) "$rc" >> "$dir/cpu.txt"
    printf '%s\t%d\n' "${command[*]}" $((SECONDS - start)) >> "$log"
    [[ $rc -eq 0 ]] && echo "steps=$refine_steps" > "$dir/done"
    return $rc
}
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
set -m
interrupted() {
    echo "interrupted: stopping the refinements (a rerun continues them)" >&2
    local pid
    for pid in $(jobs -p); do kill -INT -- "-$pid" 2>/dev/null || true; done
    wait || true
    exit 130
}
trap interrupted INT TERM
for k in "${seed_list[@]}"; do
    dir=$work/runs/refine/seed-$k
    if [[ -f $dir/done ]]; then continue; fi
    rm -f "$work/eval/refine-seed-$k.json"
    while [[ $(jobs -rp | wc -l) -ge $jobs ]]; do wait -n || true; done
    (trap : INT; refine "$k") &
done
wait || true
set +m
trap - INT TERM
for k in "${seed_list[@]}"; do
    [[ -f $work/runs/refine/seed-$k/done ]] || { echo "unfinished: refine seed $k (rerun to continue)" >&2; exit 1; }
done

# 4. Every model that was not trained on B scored on B: calibrated on B's 100, scored on its 900.
export RAYON_NUM_THREADS=$jobs
score_on_b() {
    local model=$1 out=$2
    [[ -f $out ]] && return 0
    "$bin/ssv-train" calibrate --model "$model" --labeled "$b_work/test" --n 100 --seed 0 \
        --method linear --out "$out.safetensors" > /dev/null
    "$bin/ssv-train" eval --model "$out.safetensors" --labeled "$b_work/test" --json > "$out.tmp"
    mv "$out.tmp" "$out"
    rm "$out.safetensors"
    echo "on B: $model: $(cat "$out")" >&2
}
for k in "${seed_list[@]}"; do
    score_on_b "$a_work/runs/supervised/seed-$k/v-latest.safetensors" "$work/eval/supervised-a-seed-$k.json"
    score_on_b "$a_work/runs/full/seed-$k/v-latest.safetensors" "$work/eval/full-a-seed-$k.json"
    score_on_b "$work/runs/refine/seed-$k/v-latest.safetensors" "$work/eval/refine-seed-$k.json"
done

# 5. The report.
if [[ $report_to == docs ]]; then out_dir=docs; else out_dir=$work; fi
images=$out_dir/results-domains
mkdir -p "$images"
lowest=$(printf '%s\n' "${seed_list[@]}" | sort -n | head -1)
last() { ls "$1"/$2 2>/dev/null | sort -V | tail -1; }
for pair in "b:$b_work/runs/full/seed-$lowest" "refined:$work/runs/refine/seed-$lowest"; do
    name=${pair%%:*} run_dir=${pair#*:}
    cp "$(last "$run_dir/samples" '*.png')" "$images/samples-$name.png"
    cp "$(last "$run_dir/sweeps" '*-azimuth.gif')" "$images/sweep-azimuth-$name.gif"
done
python3 scripts/python/domains_table.py --work "$work" --a-work "$a_work" --b-work "$b_work" \
    --seeds "$seeds" --steps "$steps" --refine-steps "$refine_steps" \
    "${supervised[@]}" --images results-domains \
    --out "$out_dir/results-domains.md"
echo "wrote $out_dir/results-domains.md" >&2
