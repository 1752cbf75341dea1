#!/usr/bin/env bash
# The cars half of issue 4's reproduction: SSV-Full and the supervised upper bound on synthetic
# cars (full-circle azimuth), calibrated by the rotation alignment, scored by median geodesic
# error and Acc@pi/6, written to docs/results-cars.md. Every option of scripts/reproduce.sh
# applies (--minutes, --preset, --work, --train-n, --seed, --jobs).
exec "$(dirname "$0")/reproduce.sh" --category car "$@"
