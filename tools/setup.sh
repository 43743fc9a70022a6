#!/usr/bin/env bash
# One idempotent set-up step: .venv with the pinned requirements, the wheels' CMake fix,
# and a colcon build of muscle_naf_msgs + muscle_naf into install/. A second run only
# re-checks stamps and re-runs colcon (a few seconds).
#   --bench  also install bench/requirements-bench.txt (benchmark-only packages, pinned,
#            with requirements.lock as constraints)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BENCH=
for arg in "$@"; do
  case "$arg" in
    --bench) BENCH=1 ;;
    *) echo "usage: bash tools/setup.sh [--bench]" >&2; exit 2 ;;
  esac
done
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
VPY="$ROOT/.venv/bin/python"

# Reinstall only when the requirement files change.
STAMP=.venv/.muscle_naf_requirements
WANT="$(cat requirements.txt requirements.lock | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  echo "[setup] installing pinned requirements (first run: about a minute)"
  "$VPY" -m pip install -q --disable-pip-version-check 'pip==26.3'
  "$VPY" -m pip install -q --disable-pip-version-check -r requirements.txt -c requirements.lock
  "$VPY" tools/fix_ros_wheel_cmake.py "$ROOT/.venv"
  echo "$WANT" > "$STAMP"
fi
if [ -n "$BENCH" ]; then
  BSTAMP=.venv/.muscle_naf_bench_requirements
  BWANT="$(cat bench/requirements-bench.txt requirements.lock | sha256sum | cut -d' ' -f1)"
  if [ "$(cat "$BSTAMP" 2>/dev/null)" != "$BWANT" ]; then
    echo "[setup] installing bench/requirements-bench.txt"
    "$VPY" -m pip install -q --disable-pip-version-check -r bench/requirements-bench.txt \
      -c requirements.lock
    echo "$BWANT" > "$BSTAMP"
  fi
fi

# The C++ update kernel (backward: cpp): built once beside its source (~20 s; later runs
# find it). Without a compiler the agent falls back to backward: autograd (the same maths).
"$VPY" -m naf_agent_node.kernel || echo "[setup] warning: the C++ update kernel could not be built (see above); training uses the slower autograd update"

# Build with the venv as the only underlay: colcon, CMake and rosidl all come from it.
export PATH="$ROOT/.venv/bin:$PATH"
export AMENT_PREFIX_PATH="$ROOT/.venv"
export CMAKE_PREFIX_PATH="$ROOT/.venv"
unset COLCON_PREFIX_PATH
# colcon does not descend into a folder that is itself a package: name msg_defs explicitly.
mkdir -p log
echo "[setup] colcon build"
colcon --log-base log build --base-paths . msg_defs --symlink-install \
  --event-handlers console_cohesion- status- summary+ \
  --cmake-args -DPython3_EXECUTABLE="$VPY" -DBUILD_TESTING=OFF >log/colcon_build.out 2>&1 \
  || { mkdir -p log; cat log/colcon_build.out; echo "[setup] colcon build failed"; exit 1; }
tail -n 2 log/colcon_build.out
echo "[setup] done; 'source ./env.sh' gives a shell where the nodes and interfaces work"
