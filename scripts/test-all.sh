#!/usr/bin/env bash
# The whole test suite: Rust (unit, property, integration), firmware host tests under
# sanitizers, the firmware's Cortex-M4F build check, and the Python real-peer conformance tests.
# Installs what it needs first (scripts/bootstrap.sh). Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib/stages.sh

stage "bootstrap"
scripts/bootstrap.sh

stage "cargo test"
cargo test --workspace --all-targets --locked
stage "cargo test --doc"
cargo test --workspace --doc --locked

if [ -f firmware/Makefile ]; then
  stage "firmware host tests (plain and ASan/UBSan)"
  make -s -C firmware test
  stage "firmware Cortex-M4F build check"
  make -s -C firmware arm
  stage "the app inside the real Crazyflie firmware (cf2.elf, stack budget, host tests)"
  scripts/firmware-oot.sh
fi

stage "the binaries the Python tests run"
# The Python tests run the real binaries: crazyctl (codec bridge, CLI) and radiod --sim 4.
cargo build -q --locked -p crazyctl --bin crazyctl
cargo build -q --locked -p radiod --bin radiod
BIN="${CARGO_TARGET_DIR:-$PWD/target}/debug"
export CRAZYCTL="$BIN/crazyctl" RADIOD_BIN="$BIN/radiod"
cargo build -q --locked -p radiod --example usb_trace; export USB_TRACE="$BIN/examples/usb_trace"
cargo build -q --locked -p sysid --bin sysid; export SYSID_BIN="$BIN/sysid"

stage "conformance against real peers (pytest)"
.venv/bin/python -m pytest -q tests/python

stage "Python client (stubs, Fleet/Crazyflie/Lease API, examples run against radiod --sim): mypy --strict, pytest"
(cd clients/python && ../../.venv/bin/python -m mypy)
.venv/bin/python -m pytest -q clients/python/tests

stage "end-to-end scenario: radiod --sim 4, crazyctl, the Python client, the MCAP file"
.venv/bin/python -m pytest -q tests/e2e
stages_report "scripts/test-all.sh"
