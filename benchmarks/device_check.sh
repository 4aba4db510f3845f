#!/bin/bash
# The device check (benchmarks/device_check.py's docstring): on the GPU machine, from the
# repository root, with the wheels of .whl/ carried along:
#   run(command="bash benchmarks/device_check.sh", carry=[".whl"], timeout_s=600)
# Installs the carried wheels (no network there) into /tmp/site, then runs the check on CUDA
# and writes $OUT/device_check.json and its logs. Extra arguments go to device_check.py
# (e.g. --quick, --arch cpu, --skip fit); --no-install (first) uses the Python environment as it
# is (the CPU run here: .whl/ holds the device's Python 3.12 wheels).
#
# Here, beforehand (needs PyPI): `bash benchmarks/device_check.sh --prepare` fills .whl/ (ignored
# by git through .git/info/exclude) with the device's wheels for Python 3.12 (taichi, dill),
# taichi-flow's own wheel and a copy of the PyTorch reference.
set -u
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--prepare" ]; then
  PY="${PYTHON:-.venv/bin/python}"
  grep -qx '/.whl/' .git/info/exclude 2>/dev/null || { mkdir -p .git/info; echo /.whl/ >> .git/info/exclude; }
  rm -rf .whl && mkdir -p .whl
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .whl taichi==1.7.4 dill || exit 3
  had_build=0; [ -d build ] && had_build=1
  "$PY" -m pip wheel -q --no-deps -w .whl . || exit 3
  [ "$had_build" = 0 ] && rm -rf build  # setuptools' build folder, made just now
  REF="${TAICHI_FLOW_REFERENCE:-../shared/reference/eulerflow_torch.py}"
  [ -f "$REF" ] && cp "$REF" .whl/ || echo "device_check.sh: no reference at $REF: the check will skip it"
  du -sh .whl; ls .whl
  exit 0
fi
OUT="${OUT:-device_check_out}"
mkdir -p "$OUT"
PY="${PYTHON:-python3}"
INSTALL=1
if [ "${1:-}" = "--no-install" ]; then INSTALL=0; shift; fi
if [ "$INSTALL" = 1 ] && ls .whl/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
    > "$OUT/install.log" 2>&1 || { echo "device_check.sh: pip install of .whl/ failed (see $OUT/install.log)"; exit 3; }
  export PYTHONPATH="/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
else
  echo "device_check.sh: no install (no .whl/ or --no-install): using the Python environment as it is" | tee "$OUT/install.log"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this working tree's taichi_flow and capture first
export PYTHONUNBUFFERED=1 TAICHI_FLOW_PIN=0
exec "$PY" benchmarks/device_check.py --out "$OUT" "$@"
