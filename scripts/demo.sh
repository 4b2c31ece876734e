#!/usr/bin/env bash
# The main job on what exists so far: the forward model on a bundled example profile, with a PNG
# heat map of its BRDF. (The simulated acquisition and live estimate join here as they land.)
set -euo pipefail
cd "$(dirname "$0")/.."
out=demo-output
mkdir -p "$out"
bin=.venv/bin/microbrdf
$bin forward config/examples/sawtooth.csv --out "$out/sawtooth-V.csv" --plot "$out/sawtooth-V.png"
$bin forward config/examples/sawtooth.csv --quantity brdf --ior 1.5 --out "$out/sawtooth-brdf.csv" \
  --plot "$out/sawtooth-brdf.png"
echo "wrote $out/sawtooth-V.csv, $out/sawtooth-V.png (visible measure V)"
echo "wrote $out/sawtooth-brdf.csv, $out/sawtooth-brdf.png (flatland BRDF, glass n = 1.5)"
