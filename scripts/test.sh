#!/usr/bin/env bash
# The test suite: set up .venv if needed, lint, check the layering, then pytest.
#
#   bash scripts/test.sh            every test, slow ones included: what CI runs (.ci/run)
#   bash scripts/test.sh --fast     only the tests not marked slow (pytest -m "not slow"):
#                                   the edit-test loop: ~700 tests in about 75 s on 2 cores
#
# Any other arguments go to pytest (a file, -k EXPR, -x ...), after --fast if both are given.
# Tests are marked slow by measurement (tests/conftest.py says how).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The layering contract (pyproject [tool.importlinter]): wings import downwards only, and the
# runtime never imports torch. A broken contract fails the run before the tests start.
.venv/bin/lint-imports
# Lint (pyproject [tool.ruff]: pyflakes and import order): an unused import or a name that does
# not exist fails the run here, before minutes of tests.
.venv/bin/ruff check --quiet .
# One pytest worker per CPU (pytest-xdist): each test process runs one intra-op thread
# (tests/conftest.py), so two cores halve the wall time (measured: 14 min serial, 7 min on two).
# A file's tests stay together in one worker, in file order (--dist loadfile): some check what an
# earlier test of their file did. NERDF_TEST_WORKERS=0 runs in this one process instead.
workers=(-n "${NERDF_TEST_WORKERS:-auto}" --dist loadfile)
[[ "${NERDF_TEST_WORKERS:-auto}" == "0" ]] && workers=()
if [[ "${1:-}" == "--fast" ]]; then
    shift
    exec .venv/bin/python -m pytest -q "${workers[@]}" -m "not slow" "$@"
fi
exec .venv/bin/python -m pytest -q "${workers[@]}" "$@"
