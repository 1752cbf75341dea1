#!/usr/bin/env bash
# The cars half of issue 4's reproduction: SSV-Full, SSV-Full with the paired lesson from step
# 3,000 (late-pair) and the supervised upper bound on synthetic cars (full-circle azimuth), each
# trained once per seed, calibrated by the rotation alignment, scored by median geodesic error and
# Acc@pi/6, written to docs/results-cars.md. Every option of scripts/reproduce.sh applies
# (--seeds, --jobs, --steps, --supervised-minutes, --preset, --methods, --extra, --work,
# --data-work, --train-n, --test-n, --data-seed, --checkpoint-every, --report); the defaults'
# work folder is target/reproduce-cars.
exec "$(dirname "$0")/reproduce.sh" --category car "$@"
