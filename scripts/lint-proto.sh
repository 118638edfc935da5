#!/usr/bin/env bash
# Lint and format-check proto/ with buf (rules in proto/buf.yaml: STANDARD and COMMENTS, so every
# message, field, enum value and RPC must be documented). buf comes from npm, where its package
# ships the binary, pinned and installed under target/ on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

BUF_VERSION="1.76.0"
prefix="target/buf-$BUF_VERSION"
buf="$prefix/node_modules/.bin/buf"
if [ ! -x "$buf" ]; then
  command -v npm >/dev/null 2>&1 || { echo "lint-proto: npm is required to install buf" >&2; exit 1; }
  echo "lint-proto: installing @bufbuild/buf@$BUF_VERSION into $prefix" >&2
  mkdir -p "$prefix"
  npm install --silent --no-audit --no-fund --prefix "$prefix" "@bufbuild/buf@$BUF_VERSION" >/dev/null
fi
(cd proto && "$OLDPWD/$buf" lint && "$OLDPWD/$buf" format --diff --exit-code)
echo "lint-proto: proto/ is clean"
