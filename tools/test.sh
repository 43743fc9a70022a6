#!/usr/bin/env bash
# The README's test command: all set-up (idempotent), then the whole test suite.
# Extra arguments go to pytest (e.g. `tools/test.sh -k sim -x`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash tools/setup.sh
# shellcheck disable=SC1091
source ./env.sh
export MPLBACKEND=Agg
set +e
python -m pytest test/ -q -p no:cacheprovider --timeout=600 "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "tools/test.sh: pytest collected no tests - that is a failure" >&2
  exit 1
fi
exit "$rc"
