#!/usr/bin/env bash
# The whole test suite (installs the system packages first if they are missing).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --release --all-targets
