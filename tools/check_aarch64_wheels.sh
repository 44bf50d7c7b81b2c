#!/usr/bin/env bash
# Check that every runtime and test dependency resolves to binary wheels for Linux aarch64
# (Raspberry Pi 4/5, 64-bit OS, CPython 3.11): pip refuses any source distribution here.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=$(mktemp -d)
trap 'rm -rf "$dest"' EXIT
pip download --quiet --only-binary=:all: --python-version 3.11 \
  --platform manylinux2014_aarch64 --platform manylinux_2_17_aarch64 --platform manylinux_2_28_aarch64 \
  -d "$dest" '.[test]'
echo "all dependencies of pipeodo[test] resolve to wheels for linux aarch64:"
ls "$dest" | grep -v '^pipeodo' | sed 's/^/  /'
