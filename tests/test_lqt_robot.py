"""Issue 25, item 3: LQT feedback gains on the robot, beside the thesis's stiffness map.

``tasks.execute.lqt_impedance`` is checked against the LQT solution itself (the impedance form
of the law equals ``u_t = k_t - K_t x_t`` from any state; the stationary stiffness of a
constant precision is the double integrator's ``sqrt(q / r)``), ``reproduce(gains="lqt")`` runs
on the pizza scene, and the comparison experiment's command line writes its contract.
"""
import json

import numpy as np
import pytest
import torch

from torch_tpgmm.control import lqt_gains
from torch_tpgmm.tasks.execute import lqt_impedance

pytestmark = pytest.mark.usefixtures("single_thread")


def _path(T=600, dt=0.01):
    t = np.arange(T) * dt
    p = np.stack([0.5 + 0.1 * np.sin(t), 0.1 * np.cos(2 * t), 0.2 + 0.05 * t], -1)
    g = np.random.default_rng(0)
    W = g.normal(size=(T, 3, 3)) * 0.01
    cov = W @ np.swapaxes(W, -1, -2) + 1e-4 * np.eye(3)
    return p, cov, dt


def test_impedance_form_equals_the_lqt_law_from_any_state():
    p, cov, dt = _path()
    K, D, a, r = lqt_impedance(p, cov, dt, r=1e-3)
    v = np.gradient(p, dt, axis=0)
    Q = torch.zeros(len(p), 6, 6, dtype=torch.float64)
    Q[:, :3, :3] = torch.linalg.inv(torch.as_tensor(cov))
    g = lqt_gains(torch.as_tensor(np.c_[p, v]), Q, dt=dt, r=1e-3)
    x = np.random.default_rng(1).normal(size=(len(p), 6))
    u_lqt = g.k.numpy() - np.einsum("tij,tj->ti", g.K.numpy(), x)
    u_imp = a + np.einsum("tij,tj->ti", K, p - x[:, :3]) + np.einsum("tij,tj->ti", D, v - x[:, 3:])
    np.testing.assert_allclose(u_imp, u_lqt, rtol=1e-9, atol=1e-9 * np.abs(u_lqt).max())
    assert r == 1e-3


def test_default_cost_gives_the_stationary_double_integrator_stiffness():
    """A constant isotropic precision q: far from the horizon's end the gains are the stationary
    ones of the discrete algebraic Riccati equation (SciPy's ``solve_discrete_are`` on one axis,
    ``[p, v]``), ``K^P ~ sqrt(q / r)`` in the continuous limit; the default r puts that at
    sqrt(kP_min kP_max)."""
    from scipy.linalg import solve_discrete_are
    T, dt, q = 3000, 1e-3, 1e4
    p = np.zeros((T, 3))
    cov = np.broadcast_to(np.eye(3) / q, (T, 3, 3)).copy()
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt ** 2], [dt]])
    for scale in (1.0, 0.01):
        K, D, a, r = lqt_impedance(p, cov, dt, kP_range=(200.0, 1600.0), r_scale=scale)
        assert r == pytest.approx(scale * q / (200.0 * 1600.0))
        P = solve_discrete_are(A, B, np.diag([q, 0.0]), np.array([[r]]))
        k_ref = np.linalg.solve(r + B.T @ P @ B, B.T @ P @ A)[0]         # [K^P, K^V] of one axis
        np.testing.assert_allclose(np.diag(K[T // 2]), k_ref[0], rtol=1e-6)
        np.testing.assert_allclose(np.diag(D[T // 2]), k_ref[1], rtol=1e-6)
        np.testing.assert_allclose(k_ref[0], np.sqrt(q / r), rtol=0.06)  # continuous limit (5.2 % off at 5400 1/s^2)
        np.testing.assert_allclose(K[T // 2] - np.diag(np.diag(K[T // 2])), 0.0, atol=1e-9)


def test_bad_input():
    p, cov, dt = _path(50)
    bad = cov.copy()
    bad[3] = -np.eye(3)
    with pytest.raises(ValueError, match="covariance"):
        lqt_impedance(p, bad, dt)
    with pytest.raises(ValueError, match="r"):
        lqt_impedance(p, cov, dt, r=-1.0)


def test_comparison_experiment_quick(tmp_path):
    """The command line on the pizza scene (demonstrated situations only, one LQT variant):
    both gains reproduce and follow; the contract keys are written."""
    from torch_tpgmm.experiments.lqt_comparison import main
    assert main(["--out", str(tmp_path), "--quick", "--n-new", "0", "--lqt-r-scale", "0.01"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["gains"] == ["stiffness", "lqt r x0.01"]
    assert len(m["runs"]) == 8 and all(r["followed"] for r in m["runs"])
    for g in m["gains"]:
        s = m["summary"][g]["same"]
        assert s["n"] == 4 and s["success_mean"] > 0.0
        assert np.isfinite(s["tracking_rms_m"]) and np.isfinite(s["control_effort"])
    lqt = [r for r in m["runs"] if r["gains"] != "stiffness"]
    assert all(r["lqt_r"] > 0 for r in lqt)
    assert (tmp_path / "comparison.png").stat().st_size > 10000
