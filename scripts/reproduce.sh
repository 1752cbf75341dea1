#!/usr/bin/env bash
# The paper's Table 1 on our own data (synthetic heads): SSV-Full, its two ablations, a supervised
# upper bound and a frozen-feature baseline, all with the same network and wall-time budget,
# calibrated on 100 labeled test images and scored on the other 900 (SPEC section 6).
# With --category car (what scripts/reproduce-cars.sh runs): SSV-Full and the supervised bound on
# synthetic cars (full-circle azimuth), calibrated by the rotation alignment, reported by median
# geodesic error and Acc@pi/6.
#
#   scripts/reproduce.sh [--category head|car] [--minutes M] [--preset P] [--work DIR] [--train-n N] [--seed K] [--jobs 1|2]
#
# Writes the generated section of docs/results.md (cars: docs/results-cars.md: the table, the error
# of every checkpoint, how well the supervised V reads each run's S, the commands, the wall times;
# the text after the section is kept) and
# docs/results/ (cars: docs/results-cars/: the SSV-Full run's sample grid, viewpoint sweeps and
# loss curves). With the defaults (25 minutes per run, two runs at a time) about an hour on a
# 2-core CPU (cars, whose third run trains alone: 50 minutes); the work folder keeps every run,
# its log and its evaluation for inspection, and a rerun skips the steps already done.
set -euo pipefail

minutes=25
preset=
work=
train_n=20000
test_n=1000
seed=0
category=head
jobs=2
threads=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --category) category=$2; shift 2 ;;
        --minutes) minutes=$2; shift 2 ;;
        --preset) preset=$2; shift 2 ;;
        --work) work=$2; shift 2 ;;
        --train-n) train_n=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        --jobs) jobs=$2; threads=$((jobs >= 2 ? 1 : 2)); shift 2 ;;
        -h|--help) sed -n 2,16p "$0"; exit 0 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
done
case "$category" in
    head)
        work=${work:-target/reproduce}
        methods=(full no-imc no-imc-sym supervised)
        calibration=linear
        report=results
        # S samples viewpoints from the collection's ranges (azimuth +-80, elevation +-40, tilt
        # +-30 degrees), as the paper's released command does for faces with its own ranges.
        ranges='"azimuth": [-1.396, 1.396], "elevation": [-0.698, 0.698], "tilt": [-0.524, 0.524]'
        # mini's V with S's volume rotated at 16^3 rather than 8^3: a 25-minute run does 40%
        # fewer steps but ends level (MAE 16.0 against 15.8), and at equal steps it is ahead
        # (17.4 against 19.0 at step 2,000), so a longer budget favours it (docs/results.md).
        preset=${preset:-mini-16}
        ;;
    car)
        work=${work:-target/reproduce-cars}
        methods=(full late-pair supervised)
        calibration=rotation
        report=results-cars
        # Full-circle azimuth, elevation from 35 degrees above to 5 below (negative is above in
        # SPEC's y-down convention; see docs/synthetic-data.md), tilt +-10 degrees.
        ranges='"azimuth": [-3.14159, 3.14159], "elevation": [-0.611, 0.087], "tilt": [-0.175, 0.175]'
        preset=${preset:-mini-16}  # as for heads (above), and as docs/results-cars.md was measured
        ;;
    *) echo "--category must be head or car, got $category" >&2; exit 2 ;;
esac

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
cargo build --release -p ssv-train -p ssv-infer
bin=target/release
mkdir -p "$work"
log=$work/commands.log
touch "$log"  # a record of every command run in this work folder, reruns included

# Runs a command, echoing it, and records it with its wall time in the log.
run() {
    echo "+ $*" >&2
    local start=$SECONDS
    "$@"
    printf '%s\t%d\n' "$*" $((SECONDS - start)) >> "$log"
}

# 1. Data: an unlabeled training collection and a separate labeled test set.
if [[ ! -f $work/train/labels.csv ]]; then
    rm -rf "$work/train"
    run "$bin/ssv-train" synth --category $category --n "$train_n" --size 64 --seed $((seed + 1)) --out "$work/train"
fi
if [[ ! -f $work/test/labels.csv ]]; then
    rm -rf "$work/test"
    run "$bin/ssv-train" synth --category $category --n "$test_n" --size 64 --seed $((seed + 2)) --out "$work/test"
fi

# Three departures from the released code's settings, for a CPU budget (docs/results.md):
# - the gradient penalty runs on every 4th V step with 4x its weight (lazy regularisation, as in
#   StyleGAN2): a quarter of its cost, a fifth more steps within the budget;
# - Adam's learning rate is StyleGAN2's 2e-3 rather than 5e-4: L_sv gets as far in 1,500 steps
#   as it did in about 4,500;
# - the synthetic images V learns viewpoints from (L_sv) are moved by up to 8% of their width,
#   the crop jitter of the real images, which S's centred images lack; without it V read a
#   sideways shift as a viewpoint.
sampling="\"sampling\": {$ranges}, \"gradient_penalty_every\": 4, \"adam\": {\"lr\": 0.002}, \"sv_shift\": 0.08"
mkdir -p "$work/configs"
echo "{$sampling}" > "$work/configs/full.json"
echo "{$sampling, \"losses\": {\"imc\": false}}" > "$work/configs/no-imc.json"
echo "{$sampling, \"losses\": {\"imc\": false, \"sym\": false}}" > "$work/configs/no-imc-sym.json"
# Cars: SSV-Full again, with S's paired lesson from step 3,000 only. From the start it lets S and V
# agree on a code of their own for the azimuth instead of a turn of the car
# (docs/results-cars.md); started once S turns the car, it keeps the turn. A 25-minute run ends
# near step 3,000, so the lesson needs the 45 minutes the report was measured with.
echo "{$sampling, \"sv_pair_from\": 3000}" > "$work/configs/late-pair.json"

# 2-4. Training runs with the same wall-time budget, two at a time with one core each (these
# small networks gain little from a second thread: two single-threaded runs side by side do
# nearly twice the steps of one run on two cores).
export RAYON_NUM_THREADS=$threads CANDLE_NUM_THREADS=1
# Every checkpoint is kept (--keep 100), so that the error can be traced step by step afterwards.
train_ssv() {
    local name=$1
    if [[ ! -f $work/runs/$name/v-latest.safetensors ]]; then
        # A new run: the scores of an earlier one must not be reported as its own.
        rm -rf "$work/runs/$name" "$work/s-views/$name" "$work/eval/s-views/$name.json"
        rm -f "$work/eval/steps/$name-"*.json
        run "$bin/ssv-train" train --data "$work/train/images" --preset "$preset" \
            --out "$work/runs/$name" --minutes "$minutes" --seed "$seed" \
            --config "$work/configs/$name.json" --checkpoint-every 1000 --keep 100 \
            --visuals-every 1000 \
            > "$work/$name.log" 2>&1
    fi
}
train_supervised() {
    if [[ ! -f $work/runs/supervised/v-latest.safetensors ]]; then
        rm -rf "$work/runs/supervised"
        run "$bin/ssv-train" supervise --labeled "$work/train" --preset "$preset" \
            --out "$work/runs/supervised" --minutes "$minutes" --seed "$seed" \
            > "$work/supervised.log" 2>&1
    fi
}
# Runs two commands side by side (or one after the other with --jobs 1) and fails if either does.
pair() {
    if [[ $jobs -ge 2 ]]; then
        $1 & local a=$!
        $2 & local b=$!
        wait $a && wait $b
    else
        $1 && $2
    fi
}
train_full() { train_ssv full; }
train_no_imc() { train_ssv no-imc; }
train_no_imc_sym() { train_ssv no-imc-sym; }
if [[ $category == head ]]; then
    pair train_full train_no_imc
    pair train_no_imc_sym train_supervised
else
    pair train_full train_supervised
    train_ssv late-pair
fi

mkdir -p "$work/eval"
for name in "${methods[@]}"; do
    run "$bin/ssv-train" calibrate --model "$work/runs/$name/v-latest.safetensors" \
        --labeled "$work/test" --n 100 --seed "$seed" --method "$calibration" \
        --out "$work/runs/$name/v-cal.safetensors"
    "$bin/ssv-train" eval --model "$work/runs/$name/v-cal.safetensors" --labeled "$work/test" \
        --json > "$work/eval/$name.json"
    echo "eval $name: $(cat "$work/eval/$name.json")" >&2
done

# Every checkpoint of the self-supervised runs, calibrated and scored the same way: how the error
# moved during training (a rerun scores only the new ones).
mkdir -p "$work/eval/steps"
for name in "${methods[@]}"; do
    [[ $name == supervised ]] && continue
    for ckpt in "$work/runs/$name"/ckpt-*.safetensors; do
        [[ -e $ckpt ]] || continue
        step=$(basename "$ckpt" .safetensors); step=${step#ckpt-}
        score=$work/eval/steps/$name-$step.json
        [[ -f $score ]] && continue
        "$bin/ssv-train" calibrate --model "$ckpt" --labeled "$work/test" --n 100 --seed "$seed" \
            --method "$calibration" --out "$work/eval/steps/$name-$step.safetensors" > /dev/null
        "$bin/ssv-train" eval --model "$work/eval/steps/$name-$step.safetensors" \
            --labeled "$work/test" --json > "$score.tmp"
        mv "$score.tmp" "$score"
        rm "$work/eval/steps/$name-$step.safetensors"
    done
done

# Does S draw the viewpoint it is given? Each self-supervised run's last S draws 1,000 images at
# viewpoints sampled from its ranges (`ssv-train sample`); the supervised V, calibrated on 100 of
# them, reads the rest. An S that turns the head scores near the supervised V's own error; one
# that draws an angle as something else (more hair for a higher elevation) scores near the mean.
mkdir -p "$work/eval/s-views"
for name in "${methods[@]}"; do
    [[ $name == supervised ]] && continue
    score=$work/eval/s-views/$name.json
    [[ -f $score ]] && continue
    ckpt=$(ls "$work/runs/$name"/ckpt-*.safetensors | sort -V | tail -1)
    drawn=$work/s-views/$name
    rm -rf "$drawn"
    "$bin/ssv-train" sample --model "$ckpt" --n 1000 --seed "$seed" --out "$drawn"
    "$bin/ssv-train" calibrate --model "$work/runs/supervised/v-latest.safetensors" \
        --labeled "$drawn" --n 100 --seed "$seed" --method "$calibration" \
        --out "$drawn/judge.safetensors" > /dev/null
    "$bin/ssv-train" eval --model "$drawn/judge.safetensors" --labeled "$drawn" --json > "$score.tmp"
    mv "$score.tmp" "$score"
done

# 5. Baseline: a linear regressor on frozen features of an untrained V, fitted on the same 100
# (per-angle regression has no meaning for a full-circle azimuth, so heads only).
if [[ $category == head ]]; then
    methods+=(baseline)
    "$bin/ssv-train" baseline --preset "$preset" --init-seed "$seed" --labeled "$work/test" \
        --n 100 --seed "$seed" --json > "$work/eval/baseline.json"
    echo "baseline: $(cat "$work/eval/baseline.json")" >&2
fi

# 6. The report.
images=docs/$report
mkdir -p "$images"
full=$work/runs/full
last() { ls "$full/$1"/$2 2>/dev/null | sort -V | tail -1; }
cp "$(last samples '*.png')" "$images/samples.png"
for angle in azimuth elevation tilt; do
    cp "$(last sweeps "*-$angle.gif")" "$images/sweep-$angle.gif"
done
sheet=$(last sweeps '[0-9]*[0-9].png')
if [[ -n $sheet ]]; then cp "$sheet" "$images/sweeps.png"; fi
cp "$full/loss.png" "$images/loss.png"
methods_csv=$(IFS=,; echo "${methods[*]}")
python3 scripts/python/results_table.py --work "$work" --minutes "$minutes" --preset "$preset" \
    --category "$category" --methods "$methods_csv" --calibration "$calibration" \
    --script "scripts/reproduce$([[ $category == car ]] && echo -cars).sh" --images "$report" \
    --out "docs/$report.md"
echo "wrote docs/$report.md" >&2
