#!/usr/bin/env bash
# Install torch_tpgmm with its test and docs extras (the suite builds the docs site strictly). The CPU build of torch (2.13.0, served locally
# on these machines) is installed first, so that the range `torch>=2.2` in pyproject.toml
# is already satisfied and pip does not pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install --disable-pip-version-check -q "torch==2.13.0"
python -m pip install --disable-pip-version-check -q -e ".[test,docs]"
