#!/usr/bin/env bash
# The main job on the built-in scene: set up .venv if needed, then run the whole pipeline
# (generate -> teacher -> distil NeRDF -> export ONNX -> render through onnxruntime) into runs/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/nerdf-pipeline -o runs/demo "$@"
