"""Pytest fixtures and hooks only (shared helpers live in ``tests/helpers.py``).

- ``fixtures_dir``: the external data sets copied into the repository, ``tests/data``
  (origin and licence of each file in ``tests/data/README.md``). They are part of the
  clone: a missing file is a failure, never a skip.
- ``demos_txy``: a synthetic multi-demonstration [t, x, y] data set (float64).
- ``single_thread``: one intra-op thread for the test.
- every test restores torch's default dtype; Hypothesis runs a fixed example sequence in CI.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from helpers import DATA_DIR, make_demos_txy


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return DATA_DIR


@pytest.fixture
def demos_txy() -> tuple[torch.Tensor, list[int]]:
    """(X (1000, 3) float64 rows [t, x, y], lengths [200] * 5)."""
    return make_demos_txy()


@pytest.fixture
def single_thread():
    """Run a test with one intra-op thread: on 2 shared cores, OpenMP threads competing with
    other processes make small EM loops 10x slower and the timings erratic."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _restore_default_dtype():
    """Tests (and the README example they exec) may change torch's default dtype: restore it."""
    dtype = torch.get_default_dtype()
    yield
    torch.set_default_dtype(dtype)


# Hypothesis: random exploration locally; in CI (CI=true) a fixed example sequence, so a
# submission's result does not depend on which random examples one run happens to draw.
try:
    from hypothesis import settings as _hyp_settings

    _hyp_settings.register_profile("ci", derandomize=True)
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        _hyp_settings.load_profile("ci")
except ImportError:  # hypothesis is a test extra
    pass
