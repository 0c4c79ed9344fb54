"""More frames at reproduction than demonstrated (issue 23, item 4): :func:`repeat_role`.

A via-point task learned with one via point is reproduced with two: the reproduction passes
through both, in order, and still arrives at the goal; one instance gives back the model.
"""
from __future__ import annotations

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.mixtures.frame_roles import repeat_role, role_components, role_instance_frames
from torch_tpgmm.mixtures.frames import Frames

from frames_helpers import F64, via_point_model

pytestmark = pytest.mark.usefixtures("single_thread")
PASS = 0.02  # passing through a via point: 2 % of the ~1 m workspace


@pytest.fixture(scope="module")
def fitted():
    return via_point_model(8, 6, 0)


def _frames(via, via_angle, goal=(1.0, 0.0), goal_angle=-0.6):
    pos = torch.tensor([[0.0, 0.0], list(via), list(goal)], dtype=F64)
    return Frames.from_poses(pos, torch.tensor([0.0, via_angle, goal_angle], dtype=F64))


@pytest.mark.parametrize("v1, a1, v2, a2", [((0.35, 0.30), 0.2, (0.75, 0.40), -0.2),
                                            ((0.40, 0.45), 0.0, (0.70, 0.20), -0.5),
                                            ((0.30, 0.20), 0.4, (0.60, 0.50), 0.0)])
def test_two_via_points_from_a_model_of_one(fitted, v1, a1, v2, a2):
    _, tp = fitted
    rep = repeat_role(tp, role_frame=1, n_instances=2)
    assert rep.model.n_frames == 4 and rep.frame_order == [(0, 0), (1, 0), (2, 0), (1, 1)]
    second = Frames.from_poses(torch.tensor([list(v2)], dtype=F64), torch.tensor([a2], dtype=F64))
    frames = role_instance_frames(_frames(v1, a1), 1, [second])
    t = torch.linspace(0, rep.duration, 200, dtype=F64)[:, None]
    with torch.no_grad():
        mu, _ = rep.model.regress(t, frames, [0], [1, 2])
    d1 = (mu - torch.tensor(v1, dtype=F64)).norm(dim=-1)
    d2 = (mu - torch.tensor(v2, dtype=F64)).norm(dim=-1)
    assert float(d1.min()) < PASS and float(d2.min()) < PASS
    assert int(d1.argmin()) < int(d2.argmin())  # in order
    assert float((mu[-1] - torch.tensor([1.0, 0.0], dtype=F64)).norm()) < 2 * PASS
    # the model learned with one via point passes only one of them
    with torch.no_grad():
        one, _ = tp.regress(torch.linspace(0, 1, 200, dtype=F64)[:, None], _frames(v1, a1), [0], [1, 2])
    assert float((one - torch.tensor(v2, dtype=F64)).norm(dim=-1).min()) > PASS


def test_role_components_and_one_instance_is_the_model(fitted):
    _, tp = fitted
    comps = role_components(tp, 1)
    tau = tp.means[0, comps, 0].detach()
    assert bool(((tau > 0.3) & (tau < 0.7)).all()) and comps.numel() >= 1  # around the via time 0.5
    rep = repeat_role(tp, role_frame=1, n_instances=1)
    t = torch.linspace(0, 1, 50, dtype=F64)[:, None]
    fr = _frames((0.5, 0.4), 0.1)
    with torch.no_grad():
        torch.testing.assert_close(rep.model.regress(t, fr, [0], [1, 2])[0], tp.regress(t, fr, [0], [1, 2])[0])


def test_bad_arguments(fitted):
    _, tp = fitted
    with pytest.raises(ValueError, match="role_frame"):
        repeat_role(tp, role_frame=5)
    with pytest.raises(ValueError, match="consecutive"):
        repeat_role(tp, role_frame=1, components=[0, 5])
    shifted = Frames(torch.eye(3, dtype=F64)[None], torch.tensor([[0.3, 0.5, 0.4]], dtype=F64))  # moves time
    with pytest.raises(ValueError, match="time"):
        role_instance_frames(_frames((0.5, 0.4), 0.1), 1, [shifted])
