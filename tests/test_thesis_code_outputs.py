"""The library against outputs of the thesis's own code stored in the fixtures (tests/data).

Besides their demonstrations, the fixtures hold quantities the authors' code computed from
them; where the library computes the same quantity, it must give the same numbers:

- ``tpgmm-v1.1/Data2.mat``: ``s(m).Data`` rows 2-3 are the release's virtual attractor of
  each datapoint, ``x + (x'' + kV x') / kP`` with kP = 150, kV = 20 (3.15), from the
  positions, velocities and accelerations ``s(m).Data0``; and ``s(m).p(j, t).invA``, the
  release's inverse of each frame's ``A``.
- PbDlib's ``Data02.mat`` ``Data`` and the missing-frames release's ``Data`` (the data
  projected into every frame, ``A \\ (x - b)``) are compared in ``test_frames`` and
  ``test_tpgmm`` (``test_missing_frames_fixture``).
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.io
import torch

import torch_tpgmm as tg
from torch_tpgmm.dynamics import attractor_path


@pytest.fixture(scope="module")
def data2(fixtures_dir):
    return scipy.io.loadmat(str(fixtures_dir / "tpgmm-v1.1" / "Data2.mat"))["s"][0]


def test_virtual_attractor_equals_the_release(data2):
    """(3.15) from the release's x, x', x'': its attractor to rounding (measured 1.1e-16)."""
    for demo in data2:
        D0 = torch.from_numpy(np.asarray(demo["Data0"], dtype=np.float64).T)  # (200, 7): t, x, x', x''
        want = np.asarray(demo["Data"], dtype=np.float64).T  # (200, 3): t, y
        y = attractor_path(D0[:, 1:3], D0[:, 3:5], D0[:, 5:7], 150.0, 20.0)
        np.testing.assert_allclose(D0[:, 0].numpy(), want[:, 0], rtol=0, atol=0)
        np.testing.assert_allclose(y.numpy(), want[:, 1:], rtol=0, atol=1e-14)


def test_frame_inverses_equal_the_release(data2):
    """The local-to-global maps' inverses (``A^{-1}``, used by every projection) equal the
    release's ``invA`` (blockdiag(1, 0.3162 E), E orthogonal; measured 0)."""
    for demo in data2:
        p = demo["p"]  # (P, T) structs

        def field(name):  # (T, P, ...) float64
            return np.stack([[p[j, t][name] for j in range(p.shape[0])] for t in range(p.shape[1])]).astype(np.float64)

        A_inv, _ = tg.Frames(torch.from_numpy(field("A")), torch.from_numpy(field("b")[..., 0])).inverse_affine()
        np.testing.assert_allclose(A_inv.numpy(), field("invA"), rtol=0, atol=1e-14)
