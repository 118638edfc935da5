#!/usr/bin/env bash
# Install everything the test suite needs on a fresh Debian machine. Idempotent: each step is
# skipped when its tool is already there, so a second run costs seconds.
#   - Debian: gcc-arm-none-eabi (firmware Cortex-M4F build check), python3-venv, systemd
#     (systemd-analyze, which checks examples/radiod.service).
#   - Python: a venv in .venv with pytest, and the real peers we check byte-compatibility
#     against (cflib from PyPI), and clients/python (radiod-client) installed editable.
#   - Rust: the toolchain pinned in rust-toolchain.toml (rustup installs it on first use).
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

need_apt=()
command -v arm-none-eabi-gcc >/dev/null 2>&1 || need_apt+=(gcc-arm-none-eabi libnewlib-arm-none-eabi)
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
command -v make >/dev/null 2>&1 || need_apt+=(make)
# systemd-analyze verifies examples/radiod.service (crates/radiod/tests/deploy.rs).
command -v systemd-analyze >/dev/null 2>&1 || need_apt+=(systemd)
# The Python federation test makes its TLS certificates with the openssl command.
command -v openssl >/dev/null 2>&1 || need_apt+=(openssl)
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || need_apt+=(python3-venv)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "bootstrap: apt-get install ${need_apt[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv"
  python3 -m venv .venv
fi
# Reinstall whenever the pinned requirements change (a stamp holds their hash).
want=$(sha256sum tests/requirements.txt | cut -d' ' -f1)
if [ "$(cat .venv/.requirements.sha256 2>/dev/null)" != "$want" ]; then
  # The real peers, pytest, and python-control with slycot, numpy and scipy (the LQR check).
  echo "bootstrap: pip install -r tests/requirements.txt"
  .venv/bin/pip install -q --disable-pip-version-check -r tests/requirements.txt
  echo "$want" > .venv/.requirements.sha256
fi
# The Python client, editable, so its tests run against the committed stubs in the tree.
if ! .venv/bin/python -c 'import radiod_client, grpc, mypy' >/dev/null 2>&1; then
  echo "bootstrap: pip install -e clients/python"
  .venv/bin/pip install -q --disable-pip-version-check -e 'clients/python[test,typing]'
fi

command -v cargo >/dev/null 2>&1 || { echo "bootstrap: cargo (rustup) is required" >&2; exit 1; }
