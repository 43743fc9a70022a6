#!/usr/bin/env bash
# The README's test command: all set-up (idempotent), then the whole test suite.
# Extra arguments go to pytest (e.g. `tools/test.sh -k sim -x`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash tools/setup.sh
# shellcheck disable=SC1091
source ./env.sh
# The real ros2 CLI (test/test_ros2_cli.py): a ROS install's, or one built from the shared
# ROS 2 sources by ros2-cli-setup.sh when this machine has them; otherwise those tests skip.
if ! command -v ros2 >/dev/null 2>&1; then
  R2SETUP=
  for s in "${MUSCLE_NAF_ROS2_TOOLS_SETUP:-}" "$ROOT/../shared/tools/ros2-cli-setup.sh" \
           /work/shared/tools/ros2-cli-setup.sh; do
    if [ -n "$s" ] && [ -f "$s" ]; then R2SETUP="$s"; break; fi
  done
  if [ -z "$R2SETUP" ]; then
    echo "tools/test.sh: no ros2 CLI and no ros2-cli-setup.sh: the ros2 CLI tests will skip"
  elif bash "$R2SETUP" "$ROOT" "$ROOT/build/ros2tools"; then
    # shellcheck disable=SC1091
    source "$ROOT/build/ros2tools/activate.sh"
  else
    echo "tools/test.sh: $R2SETUP failed (above): the ros2 CLI tests will skip" >&2
  fi
fi
export MPLBACKEND=Agg
set +e
# launch_testing's pytest plugins (on the path with the ros2 CLI) do not load under the
# pinned pytest: keep them out; the tests run `ros2 launch` itself.
# Two workers (pytest-xdist), each taking whole test files (module fixtures run once); each
# worker process holds its own ROS_DOMAIN_ID (test/ros_helpers.py). `-n 0`: one process.
python -m pytest test/ -q -p no:cacheprovider -p no:launch_testing -p no:launch_ros \
  --timeout=600 --durations=25 -n 2 --dist loadfile "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "tools/test.sh: pytest collected no tests - that is a failure" >&2
  exit 1
fi
exit "$rc"
