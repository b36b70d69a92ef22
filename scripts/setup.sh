#!/usr/bin/env bash
# Sets up everything ampc needs in ./.venv (CPU PyTorch; the test, Ray, docs and lint extras), plus Chromium
# for the report test.
# Usage: bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The CPU build of torch first: on this kind of machine pip finds torch 2.13.0 (CPU) on local disk.
# Elsewhere, install a CPU (or CUDA) build of torch as PyTorch's install page says, then rerun.
.venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[test,ray,do-mpc,docs,lint]"
# Headless Chromium renders report.html in one test (Debian package; skipped where apt is missing).
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || echo "warning: could not install chromium; the report rendering test will be skipped"
fi
# The Cortex-M cross compiler, newlib and QEMU build and emulate the bare-metal C export in one test
# (Debian packages; skipped where apt is missing).
if ! { command -v arm-none-eabi-gcc && command -v qemu-system-arm; } >/dev/null 2>&1 \
    && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc-arm-none-eabi \
    libnewlib-arm-none-eabi qemu-system-arm >/dev/null) \
    || echo "warning: could not install gcc-arm-none-eabi / qemu-system-arm; the emulated Cortex-M test will be skipped"
fi
.venv/bin/python -c "import ampc, casadi, torch; print('ampc', ampc.__version__, '| casadi', casadi.__version__, '| torch', torch.__version__)"
