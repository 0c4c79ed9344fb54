"""One randomness convention for the helpers too (``random_state``, as the estimators take it).

For every helper that draws random numbers: the same int gives the same output at every call; a
``torch.Generator`` seeded with that int gives the same numbers as the int (the int is a fresh
generator seeded with it); a generator that is reused advances (a second call differs); a bad
value is a ``ValueError`` naming ``random_state``. The helpers that draw with NumPy also take a
``numpy.random.Generator`` and use it as it is.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from torch_tpgmm import datasets
from torch_tpgmm.core.validation import numpy_rng, torch_generator
from torch_tpgmm.manifolds import gaussian as MG
from torch_tpgmm.manifolds.spaces import Sphere3
from torch_tpgmm.mixtures import initialisation as initialisers


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return all(_same(a[k], b[k]) for k in a)
    if torch.is_tensor(a):
        return torch.equal(a, b)
    return np.array_equal(np.asarray(a), np.asarray(b))


def _blobs():
    """Unstructured data: where k-means ends depends on its seeding."""
    return torch.randn(90, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)


_S3 = Sphere3()
_MEAN = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
_COV = 0.05 * torch.eye(3, dtype=torch.float64)

#: (name, helper of random_state): every torch-drawing helper whose randomness keyword is random_state
TORCH_HELPERS = [
    ("reaching_task", lambda rs: datasets.reaching_task(2, 20, random_state=rs).X),
    ("via_point_task", lambda rs: datasets.via_point_task(2, 20, missing={}, random_state=rs).X),
    ("observation_pattern_task", lambda rs: datasets.observation_pattern_task(1, ("both",), 20, random_state=rs).X),
    ("clapping_task", lambda rs: datasets.clapping_task(2, 20, random_state=rs).x_left),
    ("sample_reaching_situations", lambda rs: datasets.sample_reaching_situations(3, rs)),
    ("sample_via_point_situations", lambda rs: datasets.sample_via_point_situations(3, rs)),
    ("sample_observation_pattern_situations", lambda rs: datasets.sample_observation_pattern_situations(3, rs)),
    ("manifolds.gaussian.sample", lambda rs: MG.sample(_S3, _MEAN, _COV, 5, random_state=rs)),
    ("initialisation.kmeans", lambda rs: initialisers.kmeans(_blobs(), 3, random_state=rs)),
    ("initialisation.kmeans_plusplus", lambda rs: initialisers.kmeans_plusplus(_blobs(), 3, random_state=rs)),
    ("initialisation.random_responsibilities",
     lambda rs: initialisers.random_responsibilities((6,), 3, torch.float64, random_state=rs)),
    ("initialisation.responsibilities", lambda rs: initialisers.responsibilities("random", _blobs(), 3, random_state=rs)),
]

#: helpers that draw with NumPy (they also take a numpy.random.Generator)
NUMPY_HELPERS = [
    ("periodic_dataset", lambda rs: datasets.periodic_dataset("clapping", 1, 20, random_state=rs)["y"]),
]


def _numpy_task_helpers():
    from torch_tpgmm.tasks import humanoid as H
    from torch_tpgmm.tasks import pizza as pz

    return [
        ("pizza.sample_situations", lambda rs: pz.sample_situations("demo", 3, random_state=rs)),
        ("pizza.teacher_waypoints", lambda rs: pz.teacher_waypoints([0.55, 0.02, 0.4, 0.2, 0.12], rs)[0]),
        ("humanoid.random_box_path", lambda rs: H.random_box_path(rs, 50)[0]),
        ("humanoid.tracking_demo_box", lambda rs: H.tracking_demo_box(rs, 3, dt=0.05)),
        ("humanoid.clapping_teacher", lambda rs: H.clapping_teacher(rs)[0](1.0)),
        ("humanoid.sweeping_teacher", lambda rs: H.sweeping_teacher(rs)(1.0)),
    ]


@pytest.mark.parametrize("name, helper", TORCH_HELPERS, ids=[n for n, _ in TORCH_HELPERS])
def test_torch_helpers_follow_random_state(name, helper):
    assert _same(helper(5), helper(5)), "the same int must give the same numbers"
    assert _same(helper(5), helper(torch.Generator().manual_seed(5))), "an int is a generator seeded with it"
    g = torch.Generator().manual_seed(5)
    first, second = helper(g), helper(g)
    assert not _same(first, second), "a reused generator advances"
    assert not _same(helper(5), helper(6))
    with pytest.raises(ValueError, match="random_state"):
        helper("five")


@pytest.mark.parametrize("name, helper", NUMPY_HELPERS, ids=[n for n, _ in NUMPY_HELPERS])
def test_numpy_helpers_follow_random_state(name, helper):
    _check_numpy_helper(helper)


def test_task_helpers_follow_random_state():
    for name, helper in _numpy_task_helpers():
        _check_numpy_helper(helper)


def _check_numpy_helper(helper):
    assert _same(helper(5), helper(5))
    assert not _same(helper(5), helper(6))
    assert _same(helper(5), helper(np.random.default_rng(5))), "an int is numpy.random.default_rng(int)"
    t1, t2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert _same(helper(t1), helper(t2)), "a torch.Generator seeds the NumPy stream"
    assert not _same(helper(t1), helper(t2.manual_seed(2)))
    g = np.random.default_rng(3)
    assert not _same(helper(g), helper(g)), "a NumPy generator is used as it is and advances"
    with pytest.raises(ValueError, match="random_state"):
        helper(-1)


def test_none_is_torch_global_generator():
    """``None``: torch's global generator, for the NumPy helpers too (torch.manual_seed fixes both)."""
    torch.manual_seed(11)
    a = (datasets.sample_reaching_situations(2, None)["start_pos"], numpy_rng(None).random(3))
    torch.manual_seed(11)
    b = (datasets.sample_reaching_situations(2, None)["start_pos"], numpy_rng(None).random(3))
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert torch_generator(None) is None


def test_inverse_kinematics_restarts_follow_random_state():
    from torch_tpgmm.robot import load_robot

    wam = load_robot("wam")
    far = torch.tensor([[0.3, 0.4, 0.9], [0.5, -0.2, 0.6]], dtype=torch.float64)
    q0 = torch.zeros(2, wam.n_joints, dtype=torch.float64)
    kw = dict(q0=q0, max_iter=3, n_restarts=2, on_failure="return")  # too few iterations: the restarts draw
    a = wam.inverse_kinematics(far, random_state=4, **kw).q
    assert torch.equal(a, wam.inverse_kinematics(far, random_state=torch.Generator().manual_seed(4), **kw).q)
    assert not torch.equal(a, wam.inverse_kinematics(far, random_state=5, **kw).q)
    with pytest.raises(ValueError, match="random_state"):
        wam.inverse_kinematics(far, random_state=1.5, **kw)


def test_robot_sim_random_state_and_deprecated_seed():
    from torch_tpgmm.sim import RobotSim

    with RobotSim("wam", random_state=3) as a, RobotSim("wam", random_state=3) as b:
        assert a.rng.random() == b.rng.random()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new keyword never warns
        RobotSim("wam", random_state=torch.Generator().manual_seed(0)).close()
    with pytest.warns(DeprecationWarning, match="random_state"):
        old = RobotSim("wam", seed=3)
    with old, RobotSim("wam", random_state=3) as new:
        assert old.rng.random() == new.rng.random(), "seed= keeps its meaning"
    with pytest.raises(ValueError, match="random_state"):
        RobotSim("wam", seed=1, random_state=1)
