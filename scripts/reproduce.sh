#!/usr/bin/env bash
# The paper's Table 1 on our own data (synthetic heads): SSV-Full, its two ablations, a supervised
# upper bound and a frozen-feature baseline, all with the same network, each trained once per seed,
# calibrated on 100 labeled test images and scored on the other 900 (docs/method.md, "Evaluation").
# With --category car (what scripts/reproduce-cars.sh runs): SSV-Full, SSV-Full with the late
# paired lesson and the supervised bound on synthetic cars (full-circle azimuth), calibrated by the
# rotation alignment, reported by median geodesic error and Acc@pi/6.
#
#   scripts/reproduce.sh [--category head|car] [--domain a|b] [--seeds 0,1,2] [--jobs 2] [--steps 6000]
#       [--supervised-minutes 45 | --supervised-steps N] [--preset P] [--methods a,b] [--extra 'JSON-MEMBERS']
#       [--work DIR] [--data-work DIR] [--train-n 20000] [--test-n 1000] [--data-seed 0]
#       [--checkpoint-every 1000] [--report docs|none]
#
#   --domain      heads only: the collections' renderer (`synth --domain`, docs/synthetic-data.md);
#                 b's default work folder is target/reproduce-b, and its report goes there
#                 (scripts/reproduce-domains.sh reports it)
#   --seeds       each method is trained once per seed (`train --seed K`, `supervise --seed K`)
#   --jobs        runs at a time: 2 runs side by side with one core each (a queue: a new run starts
#                 as soon as one ends), or 1 run at a time on 2 threads
#   --steps       the budget of every self-supervised run, in steps
#   --supervised-minutes   the supervised bound's budget, in minutes of wall time
#   --supervised-steps     instead, in steps of `supervise`'s batch of 16 (a budget in images,
#                 the same on every machine: 3000 is the 48,000 images of a 6000-step SSV run)
#   --methods     a subset of the category's methods (heads: full, no-imc, no-imc-sym, supervised;
#                 cars: full, late-pair, supervised); default all
#   --extra       JSON members added to every self-supervised method's config, e.g.
#                 --extra '"adversarial": {"loss": "logistic_r1", "r1_gamma": 0.1}'
#   --work        where the runs and their scores go (default target/reproduce, cars
#                 target/reproduce-cars); a screen takes its own, e.g. target/screen/NAME
#   --data-work   where the synthetic train/ and test/ collections live (default: the category's
#                 default work folder), so that screens share one copy of the data
#   --data-seed K the collections are `synth --seed K+1` (train) and `--seed K+2` (test), whatever
#                 the run seeds
#   --report none leaves docs/ alone and writes the report into the work folder instead
#                 (WORK/results.md and WORK/results/, cars WORK/results-cars.md ...)
#
# Layout: WORK/runs/METHOD/seed-K/ holds a run: its checkpoints, log.txt, cpu.txt (a line per
# invocation: date, CPU model, AVX-512 or AVX2 only, wall seconds, exit status) and, once the run
# has finished, `done`. A rerun skips the runs with `done` and continues the others from their last
# checkpoint (`train --resume`; a supervised run cannot resume and starts again); the scores of
# WORK/eval/ that exist are kept. Only finished runs are scored. Fixed whatever the run seeds are:
# the data (--data-seed), the 100 calibration images (`calibrate --seed 0`, so the 900 scored
# images are the same for every run), the viewpoints and styles S draws for the "does S draw the
# viewpoint" check (`sample --seed 0`), and the baseline's untrained V (`--init-seed 0`).
#
# Writes the generated section of docs/results.md (cars: docs/results-cars.md: the table as mean
# +- sd over the seeds and each seed's value, the error of every checkpoint, how well the supervised
# V reads each run's S, every run's steps, wall time and CPU, the commands; the text after the
# section is kept) and docs/results/ (cars: docs/results-cars/: the sample grid, viewpoint sweeps
# and loss curves of SSV-Full's lowest seed). If `ssv-train kid` exists, every kept checkpoint's S
# is also scored by KID against the training images (WORK/eval/kid/). With the defaults (3 seeds,
# 6,000 steps, 45 supervised minutes, two runs at a time) about 5 hours on a 2-core CPU for heads
# (12 runs of about 45 minutes, two at a time, then the scoring), cars about 4 hours (9 runs).
# SSV_BIN=DIR uses DIR's ssv-train instead of building target/release (for testing the script).
set -euo pipefail

category=head
domain=a
seeds=0,1,2
jobs=2
steps=6000
supervised_minutes=45
supervised_steps=
preset=
methods_arg=
extra=
work=
data_work=
train_n=20000
test_n=1000
data_seed=0
every=1000
report_to=docs
while [[ $# -gt 0 ]]; do
    case "$1" in
        --category) category=$2; shift 2 ;;
        --domain) domain=$2; shift 2 ;;
        --seeds) seeds=$2; shift 2 ;;
        --jobs) jobs=$2; shift 2 ;;
        --steps) steps=$2; shift 2 ;;
        --supervised-minutes) supervised_minutes=$2; shift 2 ;;
        --supervised-steps) supervised_steps=$2; shift 2 ;;
        --preset) preset=$2; shift 2 ;;
        --methods) methods_arg=$2; shift 2 ;;
        --extra) extra=$2; shift 2 ;;
        --work) work=$2; shift 2 ;;
        --data-work) data_work=$2; shift 2 ;;
        --train-n) train_n=$2; shift 2 ;;
        --test-n) test_n=$2; shift 2 ;;
        --data-seed) data_seed=$2; shift 2 ;;
        --checkpoint-every) every=$2; shift 2 ;;
        --report) report_to=$2; shift 2 ;;
        --minutes) echo "--minutes is gone: --steps N budgets the self-supervised runs, --supervised-minutes M the supervised bound" >&2; exit 2 ;;
        --seed) echo "--seed is gone: --seeds K,L,... for the runs, --data-seed K for the data" >&2; exit 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
done
[[ $jobs =~ ^[1-9][0-9]*$ ]] || { echo "--jobs must be a positive integer, got $jobs" >&2; exit 2; }
[[ $steps =~ ^[1-9][0-9]*$ ]] || { echo "--steps must be a positive integer, got $steps" >&2; exit 2; }
[[ -z $supervised_steps || $supervised_steps =~ ^[1-9][0-9]*$ ]] \
    || { echo "--supervised-steps must be a positive integer, got $supervised_steps" >&2; exit 2; }
# The supervised bound's budget: steps when given, else minutes; its done file records it.
if [[ -n $supervised_steps ]]; then
    supervised_budget=(--steps "$supervised_steps") supervised_done="steps=$supervised_steps"
else
    supervised_budget=(--minutes "$supervised_minutes") supervised_done="minutes=$supervised_minutes"
fi
[[ $seeds =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "--seeds must be like 0,1,2, got $seeds" >&2; exit 2; }
[[ $report_to == docs || $report_to == none ]] || { echo "--report must be docs or none, got $report_to" >&2; exit 2; }
[[ $domain == a || $domain == b ]] || { echo "--domain must be a or b, got $domain" >&2; exit 2; }
[[ $domain == a || $category == head ]] || { echo "--domain b exists for heads only" >&2; exit 2; }
# Domain B's results belong to the domains report, not docs/results.md.
[[ $domain == a ]] || report_to=none
IFS=, read -r -a seed_list <<< "$seeds"
# These small networks gain little from a second thread: two single-threaded runs side by side do
# nearly twice the steps of one run on two cores.
threads=$((jobs >= 2 ? 1 : 2))
case "$category" in
    head)
        default_work=target/reproduce
        [[ $domain == a ]] || default_work=target/reproduce-$domain
        all_methods=(full no-imc no-imc-sym supervised)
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
        default_work=target/reproduce-cars
        all_methods=(full late-pair supervised)
        calibration=rotation
        report=results-cars
        # Full-circle azimuth, elevation from 35 degrees above to 5 below (negative is above
        # with y down, docs/synthetic-data.md), tilt +-10 degrees.
        ranges='"azimuth": [-3.14159, 3.14159], "elevation": [-0.611, 0.087], "tilt": [-0.175, 0.175]'
        preset=${preset:-mini-16}  # as for heads (above), and as docs/results-cars.md was measured
        ;;
    *) echo "--category must be head or car, got $category" >&2; exit 2 ;;
esac
work=${work:-$default_work}
data_work=${data_work:-$default_work}
if [[ -n $methods_arg ]]; then
    IFS=, read -r -a wanted <<< "$methods_arg"
    methods=()
    for m in "${all_methods[@]}"; do  # in the category's order
        for w in "${wanted[@]}"; do [[ $w == "$m" ]] && methods+=("$m") && break; done
    done
    for w in "${wanted[@]}"; do
        [[ " ${all_methods[*]} " == *" $w "* ]] || {
            echo "--methods: $w is not one of ${all_methods[*]}" >&2; exit 2; }
    done
else
    methods=("${all_methods[@]}")
fi

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
if [[ -n ${SSV_BIN:-} ]]; then
    bin=$SSV_BIN
else
    cargo build --release -p ssv-train -p ssv-infer
    bin=target/release
fi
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

cpu_model=$(grep -m1 'model name' /proc/cpuinfo | sed 's/^[^:]*: *//' || true)
cpu_model=${cpu_model:-unknown}
if grep -qw avx512f /proc/cpuinfo; then cpu_isa=AVX-512; else cpu_isa="AVX2 only"; fi

# Runs a training command of run folder DIR with its output appended to DIR/log.txt, and appends
# to DIR/cpu.txt the date, the CPU, its vector extension, the wall seconds and the exit status.
timed() {
    local dir=$1; shift
    echo "+ $* (log: $dir/log.txt)" >&2
    local start=$SECONDS rc=0
    "$@" >> "$dir/log.txt" 2>&1 || rc=$?
    local secs=$((SECONDS - start))
    printf '%s\t%s\t%s\t%d\t%d\n' "$(date -u +%Y-%m-%dT%H:%M:%SZ)" "$cpu_model" "$cpu_isa" \
        "$secs" "$rc" >> "$dir/cpu.txt"
    printf '%s\t%d\n' "$*" "$secs" >> "$log"
    if [[ $rc -ne 0 ]]; then
        echo "failed ($rc): $dir (see $dir/log.txt)" >&2
    fi
    return $rc
}

# 1. Data: an unlabeled training collection and a separate labeled test set, in --data-work.
data=$data_work
mkdir -p "$data"
if [[ ! -f $data/train/labels.csv ]]; then
    rm -rf "$data/train"
    run "$bin/ssv-train" synth --category $category --domain $domain --n "$train_n" --size 64 \
        --seed $((data_seed + 1)) --out "$data/train"
fi
if [[ ! -f $data/test/labels.csv ]]; then
    rm -rf "$data/test"
    run "$bin/ssv-train" synth --category $category --domain $domain --n "$test_n" --size 64 \
        --seed $((data_seed + 2)) --out "$data/test"
fi

# Every run starts from a named recipe (`train --recipe`, docs/results.md): heads from `faces`,
# the best measured for faces, cars from `cars` (full-circle azimuth, S's paired lesson from
# step 3,000). The configs add the collection's viewpoint ranges and each method's switches.
recipe=faces
[[ $category == car ]] && recipe=cars
sampling="\"sampling\": {$ranges}"
more=${extra:+, $extra}  # --extra's members, in every self-supervised config
mkdir -p "$work/configs"
if [[ $category == head ]]; then
    echo "{$sampling$more}" > "$work/configs/full.json"
    echo "{$sampling, \"losses\": {\"imc\": false}$more}" > "$work/configs/no-imc.json"
    echo "{$sampling, \"losses\": {\"imc\": false, \"sym\": false}$more}" > "$work/configs/no-imc-sym.json"
else
    # SSV-Full as the paper trains it, S's paired lesson from the start; from the start it lets
    # S and V agree on a code of their own for the azimuth instead of a turn of the car
    # (docs/results-cars.md). The cars recipe starts it once S turns the car, which keeps the turn.
    echo "{$sampling, \"sv_pair_from\": 0$more}" > "$work/configs/full.json"
    echo "{$sampling$more}" > "$work/configs/late-pair.json"
fi
if [[ -n $extra ]]; then
    python3 -c 'import json, sys; [json.load(open(p)) for p in sys.argv[1:]]' "$work/configs/"*.json \
        || { echo "--extra: the configs are not valid JSON with it: $extra" >&2; exit 2; }
fi

# 2-4. The training runs: every method once per seed, --jobs at a time.
# What defines a run (its preset and, for SSV, its config); a run folder trained with other
# settings stops the script rather than being continued or reported as this one.
settings_of() {
    local method=$1
    if [[ $method == supervised ]]; then
        echo "preset=$preset"
    else
        echo "preset=$preset recipe=$recipe config=$(cat "$work/configs/$method.json")"
    fi
}
check_settings() {
    local method=$1 dir=$2
    if [[ -f $dir/settings.txt && $(cat "$dir/settings.txt") != "$(settings_of "$method")" ]]; then
        echo "$dir was trained with other settings:" >&2
        echo "  then: $(cat "$dir/settings.txt")" >&2
        echo "  now:  $(settings_of "$method")" >&2
        echo "remove the folder to train it again, or choose another --work" >&2
        return 1
    fi
}
# The scores of a run (a run that is not finished has none: they belong to an earlier one).
clear_scores() {
    local name=$1-seed-$2
    rm -f "$work/eval/$name.json" "$work/eval/steps/$name-"*.json "$work/eval/kid/$name-"*.json \
        "$work/eval/s-views/$name.json" "$work/eval/s-views/$name.judge"
    rm -rf "$work/s-views/$name"
}
# Every checkpoint is kept (--keep 100), so that the error can be traced step by step afterwards.
train_ssv() {
    local method=$1 k=$2 dir=$work/runs/$1/seed-$2
    mkdir -p "$dir"
    settings_of "$method" > "$dir/settings.txt"
    timed "$dir" "$bin/ssv-train" train --data "$data/train/images" --preset "$preset" \
        --out "$dir" --steps "$steps" --seed "$k" --resume --recipe "$recipe" \
        --config "$work/configs/$method.json" --checkpoint-every "$every" --keep 100 \
        --visuals-every "$every"
    echo "steps=$steps" > "$dir/done"
}
train_supervised() {
    local k=$1 dir=$work/runs/supervised/seed-$1
    rm -rf "$dir"  # it cannot resume: an unfinished run starts again
    mkdir -p "$dir"
    settings_of supervised > "$dir/settings.txt"
    timed "$dir" "$bin/ssv-train" supervise --labeled "$data/train" --preset "$preset" \
        --out "$dir" "${supervised_budget[@]}" --seed "$k"
    echo "$supervised_done" > "$dir/done"
}
export RAYON_NUM_THREADS=$threads CANDLE_NUM_THREADS=1
tasks=()
for k in "${seed_list[@]}"; do
    for method in "${methods[@]}"; do
        dir=$work/runs/$method/seed-$k
        # (an unfinished supervised run starts again whatever it was)
        [[ $method == supervised && ! -f $dir/done ]] || check_settings "$method" "$dir"
        if [[ -f $dir/done ]]; then
            budget=$([[ $method == supervised ]] && echo "$supervised_done" || echo "steps=$steps")
            if [[ $(cat "$dir/done") != "$budget" ]]; then
                again=$([[ $method == supervised ]] && echo "train it again" || echo "continue it")
                echo "note: $dir finished with $(cat "$dir/done"), not $budget; kept (remove its done to $again)" >&2
            fi
            continue
        fi
        clear_scores "$method" "$k"
        tasks+=("$method:$k")
    done
done
# Each run in a process group of its own (job control), so that an interrupt reaches it whole:
# `train` then finishes its step and writes a checkpoint for the rerun to continue.
set -m
interrupted() {
    echo "interrupted: stopping the runs (a rerun continues them)" >&2
    local pid
    for pid in $(jobs -p); do kill -INT -- "-$pid" 2>/dev/null || true; done
    wait || true
    exit 130
}
trap interrupted INT TERM
for task in ${tasks[@]+"${tasks[@]}"}; do
    while [[ $(jobs -rp | wc -l) -ge $jobs ]]; do wait -n || true; done
    method=${task%:*}; k=${task#*:}
    if [[ $method == supervised ]]; then
        (trap : INT; train_supervised "$k") &
    else
        (trap : INT; train_ssv "$method" "$k") &
    fi
done
wait || true
set +m
trap - INT TERM
unfinished=()
for k in "${seed_list[@]}"; do
    for method in "${methods[@]}"; do
        [[ -f $work/runs/$method/seed-$k/done ]] || unfinished+=("$method/seed-$k")
    done
done
if [[ ${#unfinished[@]} -gt 0 ]]; then
    echo "unfinished runs (rerun to continue them): ${unfinished[*]}" >&2
    exit 1
fi

# The scoring, one command at a time on all the cores the runs had.
export RAYON_NUM_THREADS=$((jobs * threads))
mkdir -p "$work/eval"
for k in "${seed_list[@]}"; do
    for method in "${methods[@]}"; do
        dir=$work/runs/$method/seed-$k
        score=$work/eval/$method-seed-$k.json
        [[ -f $score ]] && continue
        run "$bin/ssv-train" calibrate --model "$dir/v-latest.safetensors" \
            --labeled "$data/test" --n 100 --seed 0 --method "$calibration" \
            --out "$dir/v-cal.safetensors"
        "$bin/ssv-train" eval --model "$dir/v-cal.safetensors" --labeled "$data/test" \
            --json > "$score.tmp"
        mv "$score.tmp" "$score"
        echo "eval $method seed $k: $(cat "$score")" >&2
    done
done

# Every checkpoint of the self-supervised runs, calibrated and scored the same way: how the error
# moved during training (a rerun scores only the new ones). With `ssv-train kid`, also the KID of
# each checkpoint's S against the training images.
has_kid=false
if "$bin/ssv-train" kid --help > /dev/null 2>&1; then has_kid=true; mkdir -p "$work/eval/kid"; fi
mkdir -p "$work/eval/steps"
for k in "${seed_list[@]}"; do
    for method in "${methods[@]}"; do
        [[ $method == supervised ]] && continue
        for ckpt in "$work/runs/$method/seed-$k"/ckpt-*.safetensors; do
            [[ -e $ckpt ]] || continue
            step=$(basename "$ckpt" .safetensors); step=${step#ckpt-}
            name=$method-seed-$k-$step
            score=$work/eval/steps/$name.json
            if [[ ! -f $score ]]; then
                "$bin/ssv-train" calibrate --model "$ckpt" --labeled "$data/test" --n 100 --seed 0 \
                    --method "$calibration" --out "$work/eval/steps/$name.safetensors" > /dev/null
                "$bin/ssv-train" eval --model "$work/eval/steps/$name.safetensors" \
                    --labeled "$data/test" --json > "$score.tmp"
                mv "$score.tmp" "$score"
                rm "$work/eval/steps/$name.safetensors"
            fi
            kid=$work/eval/kid/$name.json
            if $has_kid && [[ ! -f $kid ]]; then
                if "$bin/ssv-train" kid --model "$ckpt" --real "$data/train/images" --n 2000 \
                        --seed 0 --json > "$kid.tmp"; then
                    mv "$kid.tmp" "$kid"
                else  # optional: the report goes on without it, a rerun tries again
                    echo "warning: ssv-train kid failed on $ckpt" >&2
                    rm -f "$kid.tmp"
                fi
            fi
        done
    done
done

# Does S draw the viewpoint it is given? Each self-supervised run's last S draws 1,000 images at
# viewpoints sampled from its ranges (`ssv-train sample`); the supervised V, calibrated on 100 of
# them, reads the rest. An S that turns the head scores near the supervised V's own error; one
# that draws an angle as something else (more hair for a higher elevation) scores near the mean.
# The judge is the supervised V of the same seed, else that of the lowest seed in the work folder,
# else in the data work folder (a screen without a supervised run); no judge, no check.
judge_for() {
    local k=$1 folder s
    for folder in "$work/runs/supervised/seed-$k" "$work"/runs/supervised/seed-* \
            "$data_work"/runs/supervised/seed-*; do
        [[ -f $folder/done && -f $folder/v-latest.safetensors ]] && { echo "$folder/v-latest.safetensors"; return; }
    done
    return 0
}
mkdir -p "$work/eval/s-views"
for k in "${seed_list[@]}"; do
    judge=$(judge_for "$k")
    [[ -n $judge ]] || continue
    for method in "${methods[@]}"; do
        [[ $method == supervised ]] && continue
        name=$method-seed-$k
        score=$work/eval/s-views/$name.json
        if [[ -f $score && "$(cat "$work/eval/s-views/$name.judge" 2>/dev/null)" == "$judge" ]]; then
            continue
        fi
        ckpt=$(ls "$work/runs/$method/seed-$k"/ckpt-*.safetensors | sort -V | tail -1)
        drawn=$work/s-views/$name
        rm -rf "$drawn"
        "$bin/ssv-train" sample --model "$ckpt" --n 1000 --seed 0 --out "$drawn"
        "$bin/ssv-train" calibrate --model "$judge" \
            --labeled "$drawn" --n 100 --seed 0 --method "$calibration" \
            --out "$drawn/judge.safetensors" > /dev/null
        "$bin/ssv-train" eval --model "$drawn/judge.safetensors" --labeled "$drawn" --json > "$score.tmp"
        mv "$score.tmp" "$score"
        echo "$judge" > "$work/eval/s-views/$name.judge"
    done
done

# 5. Baseline: a linear regressor on frozen features of an untrained V (seed 0), fitted on the same
# 100 (per-angle regression has no meaning for a full-circle azimuth, so heads only).
report_methods=("${methods[@]}")
if [[ $category == head ]]; then
    report_methods+=(baseline)
    if [[ ! -f $work/eval/baseline.json ]]; then
        "$bin/ssv-train" baseline --preset "$preset" --init-seed 0 --labeled "$data/test" \
            --n 100 --seed 0 --json > "$work/eval/baseline.json.tmp"
        mv "$work/eval/baseline.json.tmp" "$work/eval/baseline.json"
    fi
    echo "baseline: $(cat "$work/eval/baseline.json")" >&2
fi

# 6. The report: docs/ (--report none: the work folder). The pictures are those of SSV-Full's
# lowest seed (without SSV-Full, the first self-supervised method's).
if [[ $report_to == docs ]]; then out_dir=docs; else out_dir=$work; fi
images=$out_dir/$report
mkdir -p "$images"
pictured=
for method in "${methods[@]}"; do
    [[ $method == supervised ]] && continue
    lowest=$(printf '%s\n' "${seed_list[@]}" | sort -n | head -1)
    pictured=$method:$lowest
    break
done
if [[ -n $pictured ]]; then
    pictures=$work/runs/${pictured%:*}/seed-${pictured#*:}
    last() { ls "$pictures/$1"/$2 2>/dev/null | sort -V | tail -1; }
    cp "$(last samples '*.png')" "$images/samples.png"
    for angle in azimuth elevation tilt; do
        cp "$(last sweeps "*-$angle.gif")" "$images/sweep-$angle.gif"
    done
    sheet=$(last sweeps '[0-9]*[0-9].png')
    if [[ -n $sheet ]]; then cp "$sheet" "$images/sweeps.png"; fi
    cp "$pictures/loss.png" "$images/loss.png"
fi
methods_csv=$(IFS=,; echo "${report_methods[*]}")
python3 scripts/python/results_table.py --work "$work" --data "$data" --steps "$steps" \
    --supervised-minutes "$supervised_minutes" ${supervised_steps:+--supervised-steps "$supervised_steps"} \
    --preset "$preset" --category "$category" \
    --methods "$methods_csv" --seeds "$seeds" --jobs "$jobs" --calibration "$calibration" \
    --extra "$extra" --pictures "$pictured" \
    --script "scripts/reproduce$([[ $category == car ]] && echo -cars).sh" --images "$report" \
    --out "$out_dir/$report.md"
echo "wrote $out_dir/$report.md" >&2
