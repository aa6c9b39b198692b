#!/usr/bin/env bash
# Run the test suite in ./.venv (run install.sh first). Extra arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")"
[ -x .venv/bin/python ] || { echo "test.sh: no .venv here; run: bash install.sh" >&2; exit 1; }
export GRASPDB_JAX_CACHE="${GRASPDB_JAX_CACHE:-$(pwd)/.jax_cache}"
# Two pytest-xdist workers (GRASPDB_TEST_WORKERS to change; 0 runs in this process): most of
# the suite's time is XLA compiling one program at a time on one core. Whole groups of tests
# go to one worker (tests/conftest.py names them), heaviest first, in the order given there.
workers=${GRASPDB_TEST_WORKERS:-2}
xdist=()
[ "$workers" != 0 ] && xdist=(-n "$workers" --dist loadgroup)
# The 15 slowest tests are listed at the end: the suite's wall time is a budget (bench/README.md).
.venv/bin/python -m pytest -q --durations=15 "${xdist[@]}" "$@"
rc=$?
# pytest exits 5 when it collected no test: that is a failure of the suite, not a pass.
[ $rc -eq 5 ] && echo "test.sh: no tests were collected" >&2
exit $rc
