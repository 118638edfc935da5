#!/usr/bin/env bash
# Fail if the committed Python stubs (clients/python/src/radiod_client/_proto) differ from a
# fresh generation from proto/. CI runs this, so a .proto change without regenerated stubs,
# or a hand edit of a stub, cannot land. Fix: scripts/gen-python-stubs.sh, then commit.
set -euo pipefail
cd "$(dirname "$0")/.."

committed="clients/python/src/radiod_client/_proto"
fresh="$(mktemp -d)"
trap 'rm -rf "$fresh"' EXIT

scripts/gen-python-stubs.sh "$fresh/_proto" 2>/dev/null

# Compare only generated sources: __pycache__ from running the tests is not part of it.
if ! diff -ru --exclude=__pycache__ "$committed" "$fresh/_proto"; then
  echo "check-python-stubs: the committed stubs are stale; run scripts/gen-python-stubs.sh and commit" >&2
  exit 1
fi
echo "check-python-stubs: stubs match proto/"
