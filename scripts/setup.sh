#!/usr/bin/env bash
# Install what mux-ocp needs on Debian/Ubuntu: the Ipopt C library and pkg-config (as root,
# or through sudo). Safe to run again: it installs only what is missing.
#   --openblas   also install OpenBLAS (serial) as the BLAS behind Ipopt's MUMPS: 1.6x faster
#                on big fleets (large frontal matrices), 15-20% slower on small banded ones;
#                README, "Choosing the BLAS"
set -euo pipefail
openblas=0
for a in "$@"; do
  case "$a" in
    --openblas) openblas=1 ;;
    *) echo "setup: unknown option $a (valid: --openblas)" >&2; exit 2 ;;
  esac
done
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
need=()
pkg-config --exists ipopt 2>/dev/null || need+=(coinor-libipopt-dev)
command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
# The linker cache is read whole into a variable: a pipe into `grep -q` or an awk that exits at
# the first match closes early, and under pipefail ldconfig's SIGPIPE (141) would end the script.
ldcache=$(/sbin/ldconfig -p 2>/dev/null || true)
if [ $openblas -eq 1 ] && [[ "$ldcache" != *libopenblas.so.0* ]]; then
  need+=(libopenblas0-serial)
fi
if [ ${#need[@]} -gt 0 ]; then
  echo "setup: installing ${need[*]}" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
pkg-config --modversion ipopt >/dev/null
ldcache=$(/sbin/ldconfig -p 2>/dev/null || true)
blas=$(awk '/libblas\.so\.3 /{print $NF; exit}' <<<"$ldcache")
echo "setup: Ipopt $(pkg-config --modversion ipopt) found; BLAS $(readlink -f "$blas" 2>/dev/null || echo unknown)" >&2
