#!/usr/bin/env bash
# One-time set-up on a fresh Debian machine (idempotent; fast when done):
# Embree 3 headers from Debian, the CPU build of torch 2.13.0, then torchigd
# with its test extras, built in place. Set TORCHIGD_BENCH=1 to also install
# Mitsuba 3 and LLVM 19 for the side-by-side benchmarks.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

apt_install() {  # apt_install PACKAGE...: once, with an update first
    if [ -z "${APT_UPDATED:-}" ]; then $SUDO apt-get update -q; APT_UPDATED=1; fi
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "$@"
}

if [ ! -f /usr/include/embree3/rtcore.h ]; then
    echo "== installing Embree 3 (libembree-dev)"
    apt_install libembree-dev
fi

PY=${PYTHON:-python3}
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
if ! $PY -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
    echo "== installing torch 2.13.0 (CPU)"
    $PY -m pip install -q torch==2.13.0
fi
# Rebuild only when the extension is missing or older than its sources.
so=$(ls torchigd/_tracer*.so 2>/dev/null | head -n 1 || true)
if [ -z "$so" ] || [ -n "$(find csrc setup.py pyproject.toml -newer "$so" -type f | head -n 1)" ] \
        || ! $PY -c "import torchigd, pytest, embreex, hypothesis" 2>/dev/null; then
    $PY -m pip install -q "setuptools>=64" wheel "pybind11>=2.11"
    echo "== building torchigd"
    $PY -m pip install -q --no-build-isolation -e ".[test]"
fi

if [ -n "${TORCHIGD_BENCH:-}" ]; then
    if [ ! -e /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 ]; then apt_install libllvm19; fi
    $PY -m pip install -q mitsuba==3.9.1 drjit==1.5.0
fi
$PY -c "import torchigd, torchigd._tracer; print('torchigd', torchigd.__version__, 'ready')"
