#!/usr/bin/env bash
# Install what mux-ocp needs on Debian/Ubuntu: the Ipopt C library and pkg-config (as root,
# or through sudo). Safe to run again: it installs only what is missing.
set -euo pipefail
need=()
pkg-config --exists ipopt 2>/dev/null || need+=(coinor-libipopt-dev)
command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "setup: installing ${need[*]}" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
pkg-config --modversion ipopt >/dev/null
echo "setup: Ipopt $(pkg-config --modversion ipopt) found" >&2
