#!/usr/bin/env bash
# The test suite: set up .venv if needed, lint, check the layering, then pytest.
#
#   bash scripts/test.sh            every test, slow ones included: what CI runs (.ci/run)
#   bash scripts/test.sh --fast     only the tests not marked slow (pytest -m "not slow"):
#                                   the edit-test loop: ~700 tests in about 2 minutes on 2 cores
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
if [[ "${1:-}" == "--fast" ]]; then
    shift
    exec .venv/bin/python -m pytest -q -m "not slow" "$@"
fi
exec .venv/bin/python -m pytest -q "$@"
