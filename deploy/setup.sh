#!/usr/bin/env bash
# Installs what building and testing DeMAIT-rs needs on a bare Debian machine with Rust:
# cmake (the nlopt crate builds NLopt from source), socat (serial pseudo-terminal tests),
# rsvg-convert (the pictures are rendered to PNG in a test), pymavlink (the MAVLink
# interoperability test) and mcap (a recording is read back with the official Python reader). Safe to run again: it installs only what is missing.
set -euo pipefail
need_apt=()
command -v cmake >/dev/null 2>&1 || need_apt+=(cmake)
command -v socat >/dev/null 2>&1 || need_apt+=(socat)
command -v c++ >/dev/null 2>&1 || need_apt+=(g++)
command -v rsvg-convert >/dev/null 2>&1 || need_apt+=(librsvg2-bin)
if [ "${#need_apt[@]}" -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "setup: installing ${need_apt[*]}" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi
if [ "${DEMAIT_SKIP_PYTHON:-0}" != "1" ]; then
  if ! python3 -c "import pymavlink" >/dev/null 2>&1; then
    echo "setup: installing pymavlink" >&2
    python3 -m pip install --quiet pymavlink
  fi
  if ! python3 -c "import mcap" >/dev/null 2>&1; then
    echo "setup: installing mcap" >&2
    python3 -m pip install --quiet mcap
  fi
fi
