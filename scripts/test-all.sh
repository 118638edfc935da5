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
# The Python tests run the real binaries: crazyctl (codec bridge, CLI), radiod --sim 4, cfsim,
# sysid and the usb_trace, record_demo and mocap emit examples. `cargo test --workspace
# --all-targets` above compiled every one of them with the workspace's unified feature set, but
# leaves the examples under hashed names only; `cargo build` of the same targets (dev-dependencies
# active, as for the tests) reuses those units and links them under their own names in seconds.
# A `cargo build -p` would resolve features for that package alone and rebuild much of the tree
# (about 4 minutes in CI).
cargo build --workspace --all-targets --locked -q
BIN="${CARGO_TARGET_DIR:-$PWD/target}/debug"
export CRAZYCTL="$BIN/crazyctl" RADIOD_BIN="$BIN/radiod" CFSIM="$BIN/cfsim" SYSID_BIN="$BIN/sysid" \
  USB_TRACE="$BIN/examples/usb_trace" RECORD_DEMO="$BIN/examples/record_demo" \
  MOCAP_EMIT="$BIN/examples/emit"
for b in "$CRAZYCTL" "$RADIOD_BIN" "$CFSIM" "$SYSID_BIN" "$USB_TRACE" "$RECORD_DEMO" "$MOCAP_EMIT"; do
  [ -x "$b" ] || { echo "test-all: $b was not built by cargo build --workspace --all-targets" >&2; exit 1; }
done

stage "conformance against real peers (pytest)"
.venv/bin/python -m pytest -q tests/python

stage "Python client (stubs, Fleet/Crazyflie/Lease API, examples run against radiod --sim): mypy --strict, pytest"
(cd clients/python && ../../.venv/bin/python -m mypy)
.venv/bin/python -m pytest -q clients/python/tests

stage "end-to-end scenario: radiod --sim 4, crazyctl, the Python client, the MCAP file"
.venv/bin/python -m pytest -q tests/e2e
stages_report "scripts/test-all.sh"
