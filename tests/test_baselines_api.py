"""The baselines package: exports, one interface, differentiability of the reproductions."""

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm import baselines

from helpers import frames_or_namespace, two_frame_demos


pytestmark = pytest.mark.usefixtures("single_thread")


def test_exports():
    for name in ("MultiStreamGMR", "PGMM", "GPRTrajectoryDatabase", "HMM", "GaussianProcess"):
        assert name in baselines.__all__ and getattr(tg.baselines, name) is getattr(baselines, name)
    with pytest.raises(AttributeError):
        baselines.NoSuchBaseline  # noqa: B018


@pytest.mark.parametrize("name", ["MultiStreamGMR", "PGMM", "GPRTrajectoryDatabase"])
def test_same_interface_and_gradcheck(name):
    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    model = getattr(baselines, name)(3, 2, 3).fit(X, frames, lengths=lengths)
    fr = frames_or_namespace(frames.A[0], frames.b[0])
    mean, cov = model.regress(t[:, None], fr, [0], [1, 2])
    assert mean.shape == (30, 2) and cov.shape == (30, 2, 2)
    assert torch.isfinite(mean).all() and (torch.linalg.eigvalsh(cov) > 0).all()
    x = t[::6, None].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: model.regress(x, fr, [0], [1, 2]), (x,))


def test_hmm_regress_gradcheck():
    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    hmm = baselines.HMM(4, 3).fit(X, lengths=lengths)
    x = t[::5, None].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: hmm.regress(x, [0], [1, 2]), (x,))
