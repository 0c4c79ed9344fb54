#!/usr/bin/env bash
# The README's test command: install, then run the whole test suite (notebooks included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
export MPLBACKEND=Agg
python -m pytest -q "$@"
