#!/usr/bin/env bash
# The test suite as `make test` runs it. With arguments (a subset: `make test PYTEST_ARGS="tests/test_x.py -x"`) it is
# one plain pytest run. Without, two phases: every test not marked `serial` on PYTEST_WORKERS processes (default 2,
# one test file per process at a time, so module fixtures are built once), then the `serial` ones (browser tests and
# those that time a stream against the clock, tests/conftest.py SERIAL_FILES) in one process, alone on the machine
# as they were written to be. PYTEST_WORKERS=0 runs everything in one process. The exit code is the first phase's
# failure, else the second's.
set -uo pipefail
PY="${PY:-.venv/bin/python}"
WORKERS="${PYTEST_WORKERS:-2}"
if [ "$#" -gt 0 ] || [ "$WORKERS" = "0" ]; then
    exec "$PY" -m pytest "$@"
fi
started=$SECONDS
"$PY" -m pytest -n "$WORKERS" --dist loadfile -m "not serial"
first=$?
echo "# parallel phase: exit $first after $((SECONDS - started)) s; now the serial phase" >&2
"$PY" -m pytest -m serial
second=$?
echo "# serial phase: exit $second; $((SECONDS - started)) s in all" >&2
if [ "$first" -ne 0 ]; then exit "$first"; fi
exit "$second"
