#!/usr/bin/env bash
# The README's test command: install, then run the whole test suite (notebooks included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
export MPLBACKEND=Agg
# one intra-op thread: the suite is many small tensors, where a second OpenMP thread only
# adds synchronisation (and oversubscribes a shared 2-core machine); override if you like
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
python -m pytest -q "$@"
