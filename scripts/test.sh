#!/usr/bin/env bash
# The test suite: set up .venv if needed, then pytest (slow tests included, as CI runs them).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q "$@"
