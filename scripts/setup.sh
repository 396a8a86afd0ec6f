#!/usr/bin/env bash
# Installs jaxrt + fitting (editable) with the test extras, and Debian's libLLVM 19 for
# Mitsuba 3's llvm_ad_rgb variant (the system LLVM 15 aborts in it). Safe to run twice.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -e /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 ] && command -v apt-get >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq libllvm19 >/dev/null) || echo "setup: libllvm19 not installed; Mitsuba's llvm variant will be skipped" >&2
  fi
fi
python -m pip install -q -c scripts/constraints.txt -e ".[test,embree]"
