#!/usr/bin/env bash
# The main job: install what is missing, build, solve the paper's satellite scenario and
# verify the result. Outputs go to out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --quiet
./target/release/mux-ocp solve scenarios/two_satellites.toml --out-dir out
./target/release/mux-ocp verify out/two_satellites.csv
