#!/usr/bin/env bash
# The README's main job: install, then learn a task-parameterized skill from the built-in
# demonstrations and reproduce it in new situations, writing figures and metrics to results/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
export MPLBACKEND=Agg
python -m torch_tpgmm demo --out "${1:-results}"
