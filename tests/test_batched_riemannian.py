"""A batch of RiemannianGMMs fitted in one call equals the separate fits of its members
(issue 21 item 5): every initialiser, full and diagonal covariances, members that stop at
different iterations; on R^d a batched RiemannianGMM equals a batched GMM (a peer); bad
shapes raise a ValueError naming ``X`` or ``batch_shape``."""
from __future__ import annotations

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.manifolds import Euclidean, Product, RiemannianGMM, Sphere3

D64 = torch.float64
POSE = Product(Euclidean(1), Sphere3())


def time_and_orientation(seed: int, n: int = 60) -> torch.Tensor:
    """(n, 5): time in [0, 1] and a quaternion near one of two orientations (the second half
    about 90 degrees away), half of the signs flipped (the same orientations)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, n, dtype=D64)
    centre = torch.where(t[:, None] > 0.5, torch.tensor([1.0, 1.0, 0, 0], dtype=D64), torch.tensor([1.0, 0, 0, 0],
                                                                                                   dtype=D64))
    q = centre + 0.2 * torch.randn(n, 4, generator=g, dtype=D64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(torch.rand(n, 1, generator=g, dtype=D64) < 0.5, -q, q)
    return torch.cat([t[:, None], q], -1)


def max_difference(batched: RiemannianGMM, separate: list[RiemannianGMM]) -> float:
    """Largest absolute difference of weights, means and covariances, member by member."""
    out = 0.0
    for i, m in enumerate(separate):
        for a, b in ((batched.weights[i], m.weights), (batched.means[i], m.means),
                     (batched.covariances[i], m.covariances)):
            out = max(out, float((a - b).abs().max()))
    return out


@pytest.mark.parametrize("init,covariance_type", [("kbins", "full"), ("kmeans", "full"), ("random", "full"),
                                                  ("kmeans", "diag")])
def test_batched_fit_equals_separate_fits(init, covariance_type):
    X = torch.stack([time_and_orientation(s) for s in range(3)])  # (3, 60, 5)
    kw = dict(init=init, covariance_type=covariance_type, random_state=1, tol=1e-5,
              n_init=2 if covariance_type == "diag" else 1)  # restarts: kept per member
    batched = RiemannianGMM(2, POSE, batch_shape=(3,), **kw).fit(X, lengths=[30, 30])
    separate = [RiemannianGMM(2, POSE, **kw).fit(X[i], lengths=[30, 30]) for i in range(3)]
    assert max_difference(batched, separate) < 1e-10
    assert batched.n_iter_.tolist() == [m.n_iter_ for m in separate]
    assert batched.converged_.tolist() == [m.converged_ for m in separate]
    for i, m in enumerate(separate):  # a member that stopped repeats its last entry
        h = batched.log_likelihood_history_[:, i]
        n = m.n_iter_ + 1
        assert torch.allclose(h[:n], m.log_likelihood_history_, rtol=0, atol=1e-10)
        assert bool((h[n:] == h[n - 1]).all())
    assert torch.allclose(batched.score(X), torch.tensor([m.score(X[i]) for i, m in enumerate(separate)], dtype=D64),
                          rtol=0, atol=1e-10)


def test_members_stop_on_their_own_and_two_batch_dims():
    X = torch.stack([time_and_orientation(s, 40) for s in range(4)]).reshape(2, 2, 40, 5)
    batched = RiemannianGMM(2, POSE, batch_shape=(2, 2)).fit(X)
    separate = [RiemannianGMM(2, POSE).fit(x) for x in X.reshape(4, 40, 5)]
    assert batched.n_iter_.shape == (2, 2)
    assert batched.n_iter_.flatten().tolist() == [m.n_iter_ for m in separate]
    assert len(set(m.n_iter_ for m in separate)) > 1  # the members really stop at different iterations
    flat = RiemannianGMM.from_parameters(POSE, batched.weights.reshape(4, 2), batched.means.reshape(4, 2, 5),
                                         batched.covariances.reshape(4, 2, 4, 4))
    assert max_difference(flat, separate) < 1e-10


def test_euclidean_batch_equals_batched_gmm():
    g = torch.Generator().manual_seed(0)
    X = torch.cat([torch.randn(2, 50, 2, generator=g, dtype=D64), 3 + torch.randn(2, 50, 2, generator=g, dtype=D64)],
                  -2)
    ours = RiemannianGMM(2, Euclidean(2), batch_shape=(2,), init="kmeans", random_state=1).fit(X)
    peer = tg.GMM(2, 2, batch_shape=(2,), init="kmeans", random_state=1).fit(X)
    assert torch.allclose(ours.means, peer.means, rtol=0, atol=1e-8)
    assert torch.allclose(ours.covariances, peer.covariances, rtol=0, atol=1e-8)
    assert torch.allclose(ours.weights, peer.weights, rtol=0, atol=1e-8)


def test_bad_batched_input_names_x_or_batch_shape():
    X = torch.stack([time_and_orientation(s, 20) for s in range(2)])
    with pytest.raises(ValueError, match="X.*batch_shape"):
        RiemannianGMM(2, POSE).fit(X)  # a batch of data for one model
    with pytest.raises(ValueError, match="X.*batch_shape"):
        RiemannianGMM(2, POSE, batch_shape=(3,)).fit(X)  # 2 members of data for 3 models
    with pytest.raises(ValueError, match="X.*batch_shape"):
        RiemannianGMM(2, POSE, batch_shape=(2,)).fit(X[0])  # no batch dimension
    with pytest.raises(ValueError, match="X"):
        RiemannianGMM(2, POSE, batch_shape=(2,)).fit(X[..., :3])  # not points of the manifold
    model = RiemannianGMM(2, POSE, batch_shape=(2,)).fit(X)
    with pytest.raises(ValueError, match="batch_shape"):
        model.sample(3)
