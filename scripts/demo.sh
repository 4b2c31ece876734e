#!/usr/bin/env bash
# The main job on the simulated instrument: acquire the paper's sweep of a virtual sample (emulated
# Dynamixel bus, Modbus lamp and SCPI meter; 1 % detector noise), estimate its cross-section from
# the session, and draw the results. Everything lands in demo-output/.
set -euo pipefail
cd "$(dirname "$0")/.."
out=demo-output
mkdir -p "$out"
# everything the demo writes stays in demo-output/: a fresh calibration store (so the simulated
# instrument is calibrated, dark and reference, as the README says) and the sessions
rm -rf "$out/data" "$out/gui-session.h5"
export MICROBRDF_DATA_DIR="$PWD/$out/data" MICROBRDF_SESSION_DIR="$PWD/$out/sessions"
bin=.venv/bin/microbrdf
sample=config/examples/facets-half-degree.csv
step=${DEMO_STEP_DEG:-1}

echo "== 1. the forward model of the virtual sample"
$bin forward "$sample" --out "$out/sample-V.csv" --step-deg "$step" --plot "$out/sample-V.png"

echo "== 2. simulated acquisition of the 'paper' plan (step ${step} deg, live estimate)"
$bin acquire --simulated --sample "$sample" --plan paper --step-deg "$step" --speed fast \
  --out "$out/session.h5" --force
$bin info "$out/session.h5"

echo "== 3. the estimate from the session (unit width)"
$bin estimate "$out/session.h5" --out "$out/estimate.csv" --report "$out/estimate.json" \
  --plot "$out/estimate.png"

echo "== 4. the application, offscreen, after 200 points"
QT_QPA_PLATFORM=offscreen $bin gui --simulated --sample "$sample" --out "$out/gui-session.h5" \
  --screenshot "$out/gui.png" --after-points 200

echo "wrote: $(cd "$out" && ls | tr '\n' ' ')"
