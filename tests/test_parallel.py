"""The experiments' one pool helper (``torch_tpgmm.experiments.parallel``): order, backends, errors.

The experiments' own parallel runs are tested where they live: a sweeping case in a worker equals
the serial case to the bit (``tests/test_sweeping.py``), the pizza comparison with two workers
equals the serial run apart from its timings (``tests/test_pizza.py``).
"""
from __future__ import annotations

import importlib.util

import pytest
import torch

from torch_tpgmm.datasets.synthetic import reaching_task
from torch_tpgmm.experiments import parallel, sweeping


def test_serial_keeps_order_and_sweeping_keeps_the_helpers_name():
    assert parallel.pool_map(abs, [-3, 2, -1], 1) == [3, 2, 1]
    assert sweeping._pool_map is parallel.pool_map and sweeping.default_workers is parallel.default_workers


def test_unknown_backend_is_refused_naming_it():
    with pytest.raises(ValueError, match="backend"):
        parallel.pool_map(abs, [1, 2], 2, backend="dask")


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="Ray is installed")
def test_ray_backend_without_ray_says_how_to_install_it():
    with pytest.raises(ValueError, match=r"pip install .*torch_tpgmm\[ray\]"):
        parallel.check_backend("ray")


def test_ray_workers_equal_serial():
    """Ray tasks (a local Ray instance) give the serial results in the jobs' order."""
    pytest.importorskip("ray")
    jobs = [2, 3, 4]
    serial = parallel.pool_map(reaching_task, jobs, 1)
    ray_out = parallel.pool_map(reaching_task, jobs, 2, backend="ray")
    for a, b in zip(serial, ray_out):
        assert torch.equal(a.X, b.X) and torch.equal(a.frames.A, b.frames.A)
