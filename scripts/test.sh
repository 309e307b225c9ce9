#!/usr/bin/env bash
# The test suite: set up .venv if needed, then pytest (slow tests included, as CI runs them).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The layering contract (pyproject [tool.importlinter]): wings import downwards only, and the
# runtime never imports torch. A broken contract fails the run before the tests start.
.venv/bin/lint-imports
exec .venv/bin/python -m pytest -q "$@"
