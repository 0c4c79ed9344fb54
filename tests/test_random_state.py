"""One randomness convention for the helpers too (``random_state``, as the estimators take it).

For every helper that draws random numbers: the same int gives the same output at every call; a
``torch.Generator`` seeded with that int gives the same numbers as the int (the int is a fresh
generator seeded with it); a generator that is reused advances (a second call differs); a bad
value is a ``ValueError`` naming ``random_state``. The helpers that draw with NumPy also take a
``numpy.random.Generator`` and use it as it is.
"""
from __future__ import annotations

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


def test_robot_sim_and_scene_follow_random_state():
    """``RobotSim(random_state=)`` and ``Scene(random_state=)`` (which passes it on): ``self.rng`` as
    :func:`numpy_rng` makes it; the old ``seed=`` keyword is gone (no compatibility layer)."""
    from torch_tpgmm.sim import RobotSim
    from torch_tpgmm.tasks.scene import Scene

    for make in (lambda rs: RobotSim("wam", random_state=rs), lambda rs: Scene(random_state=rs)):
        draws = []
        for rs in (3, 3, np.random.default_rng(3), torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)):
            obj = make(rs)
            sim = obj.sim if isinstance(obj, Scene) else obj
            draws.append(sim.rng.random(2))
            sim.close()
        assert np.array_equal(draws[0], draws[1]) and np.array_equal(draws[0], draws[2])
        assert np.array_equal(draws[3], draws[4]) and not np.array_equal(draws[0], draws[3])
        for bad in ("three", -1, 1.5):
            with pytest.raises(ValueError, match="random_state"):
                make(bad)
    with pytest.raises(TypeError):
        RobotSim("wam", seed=3)
    with pytest.raises(TypeError):
        Scene(seed=3)


def test_no_deprecation_shims_left():
    """No compatibility layer before a first release: the renamed-keyword helper is gone."""
    from torch_tpgmm.core import validation

    assert not hasattr(validation, "renamed_keyword") and not hasattr(validation, "UNSET")


def test_int_seed():
    """:func:`int_seed`: an int is itself; a generator gives one draw (it advances); None draws from
    torch's global generator; anything else is refused naming the argument."""
    from torch_tpgmm.core.validation import int_seed

    assert int_seed(0) == 0 and int_seed(7) == 7 and isinstance(int_seed(np.int64(7)), int)
    g = torch.Generator().manual_seed(2)
    a, b = int_seed(g), int_seed(g)
    assert a != b and a == int_seed(torch.Generator().manual_seed(2))
    n = np.random.default_rng(2)
    assert int_seed(n) != int_seed(n) and int_seed(np.random.default_rng(2)) == int_seed(np.random.default_rng(2))
    torch.manual_seed(5)
    c = int_seed(None)
    torch.manual_seed(5)
    assert int_seed(None) == c and 0 <= c < 2**63 - 1
    for bad in ("0", -1, 1.5, True, [0, 1]):
        with pytest.raises(ValueError, match="random_state"):
            int_seed(bad)
    with pytest.raises(ValueError, match="grain_random_state"):
        int_seed("x", "grain_random_state")


def _sweep_situation():
    from torch_tpgmm.tasks.sweeping import SweepingTask

    return SweepingTask.layout(0.05, -0.1, 0.02, [0.0, 0.01, -0.01], [0.005, -0.005, 0.0], [0.05, -0.04, 0.03],
                               [(0.14, 0.06), (0.13, 0.055)])


def test_sweeping_teacher_helpers_follow_random_state():
    """The sweeping teacher's and the shared teacher's helpers: ``random_state`` as the NumPy helpers
    take it (their former ``rng`` argument, a NumPy generator, is one of its values)."""
    from torch_tpgmm.experiments.sweeping_beyond import distractor_frames
    from torch_tpgmm.mixtures.frames import Frames
    from torch_tpgmm.tasks.sweeping import teacher_waypoints
    from torch_tpgmm.tasks.teacher import smooth_noise, vary_timing

    sit = _sweep_situation()
    fr = Frames(torch.eye(5, dtype=torch.float64).expand(3, 2, 5, 5), torch.zeros(3, 2, 5, dtype=torch.float64))
    helpers = [
        ("sweeping.teacher_waypoints", lambda rs: teacher_waypoints(sit, rs)),
        ("teacher.vary_timing", lambda rs: vary_timing([1.0, 0.5, 2.0], rs, 0.2)),
        ("teacher.smooth_noise", lambda rs: smooth_noise(50, 2, rs, 0.01, 0.01)),
        ("sweeping_beyond.distractor_frames", lambda rs: distractor_frames(fr, rs).b),
    ]
    for name, helper in helpers:
        _check_numpy_helper(helper)
    nominal = teacher_waypoints(sit, vary=False)
    assert np.array_equal(nominal, teacher_waypoints(sit, 5, vary=False)), "vary=False draws nothing"
    assert not np.array_equal(nominal, teacher_waypoints(sit, 5))
    with pytest.raises(ValueError, match="random_state"):
        teacher_waypoints(sit, "five", vary=False)


def test_sweeping_task_follows_random_state():
    """``SweepingTask(random_state=)``: one integer seed (an int is itself, a generator gives one draw)
    from which the situation sampler and the simulator derive; the same int, the same situations."""
    from torch_tpgmm.tasks.sweeping import SweepingTask

    def situations(rs):
        task = SweepingTask(random_state=rs, n_grains=0)
        try:
            return task.seed, np.stack([s.pan for s in task.sample_demonstrations(3, n_missing=0)])
        finally:
            task.scene.close()

    s5, p5 = situations(5)
    assert s5 == 5 and np.array_equal(p5, situations(5)[1])
    assert not np.array_equal(p5, situations(6)[1])
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    a, b = situations(g1), situations(g2)
    assert a[0] == b[0] and np.array_equal(a[1], b[1]), "equal generators, equal tasks"
    assert situations(g1)[0] != a[0], "a reused generator advances"
    assert situations(np.random.default_rng(4))[0] == situations(np.random.default_rng(4))[0]
    for bad in ("five", -1, 2.5):
        with pytest.raises(ValueError, match="random_state"):
            SweepingTask(random_state=bad)
    with pytest.raises(TypeError):
        SweepingTask(seed=0)


def test_sweeping_grains_follow_random_state():
    """``SweepingTask.build(grain_random_state=)`` and ``Scene.add_loose_bodies(random_state)``: the
    same int places the same grains, another int others; a bad value is refused by name."""
    from torch_tpgmm.tasks.sweeping import SweepingTask

    task = SweepingTask(random_state=0, n_grains=5)
    sit = _sweep_situation()
    try:
        def grains(rs):
            task.build(sit, grain_random_state=rs)
            return task.grains()[0]

        a = grains(3)
        assert np.array_equal(a, grains(3)) and np.array_equal(a, grains(np.random.default_rng(3)))
        assert np.array_equal(grains(torch.Generator().manual_seed(1)), grains(torch.Generator().manual_seed(1)))
        assert not np.array_equal(a, grains(4))
        with pytest.raises(ValueError, match="grain_random_state"):
            task.build(sit, grain_random_state="three")
        task.build(sit, grains=False)
        with pytest.raises(ValueError, match="random_state"):
            task.scene.add_loose_bodies("dust1", 2, 1.5)
    finally:
        task.scene.close()


@pytest.mark.parametrize("call", [
    "sweeping.run", "sweeping_beyond.run", "pizza.run", "lqt_comparison.run", "reaching_demo.run",
    "sweeping_check.check_seed", "comparison.step_time_vs_frames"])
def test_experiments_refuse_a_bad_random_state(call, tmp_path):
    """Every experiment's entry point takes ``random_state`` (the CLIs' ``--seed``) and refuses a bad
    one by name before it starts work."""
    import importlib

    mod, fn = call.split(".")
    f = getattr(importlib.import_module(f"torch_tpgmm.experiments.{mod}"), fn)
    kw = {} if mod in ("sweeping_check", "comparison") else {"out": tmp_path / "out"}
    with pytest.raises(ValueError, match="random_state"):
        f(random_state="zero", **kw)
    with pytest.raises(TypeError):
        f(seed=0, **kw)
