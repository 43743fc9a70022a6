#!/usr/bin/env bash
# The README's main job: all set-up (idempotent), then train + evaluate point2d_6 through the
# ROS 2 nodes over DDS: the sim node and the agent node in one process (--compose, the faster
# way on few cores; the same episodes as separate processes), the episode recorder in its own.
# Extra arguments go to muscle_naf_bringup (e.g. `tools/main.sh --env point2d_14 --steps 80000`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash tools/setup.sh
# shellcheck disable=SC1091
source ./env.sh
export MPLBACKEND=Agg
exec muscle_naf_bringup train --env point2d_6 --steps 100000 --eval-episodes 500 --compose "$@"
