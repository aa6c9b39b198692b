#!/usr/bin/env bash
# Run the test suite in ./.venv (run install.sh first). Extra arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")"
[ -x .venv/bin/python ] || { echo "test.sh: no .venv here; run: bash install.sh" >&2; exit 1; }
export GRASPDB_JAX_CACHE="${GRASPDB_JAX_CACHE:-$(pwd)/.jax_cache}"
.venv/bin/python -m pytest -q "$@"
rc=$?
# pytest exits 5 when it collected no test: that is a failure of the suite, not a pass.
[ $rc -eq 5 ] && echo "test.sh: no tests were collected" >&2
exit $rc
