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
    X = torch.stack([time_and_orientation(s, 40) for s in range(2)])  # (2, 40, 5)
    kw = dict(init=init, covariance_type=covariance_type, random_state=1, tol=1e-5,
              n_init=2 if covariance_type == "diag" else 1)  # restarts: kept per member
    batched = RiemannianGMM(2, POSE, batch_shape=(2,), **kw).fit(X, lengths=[20, 20])
    separate = [RiemannianGMM(2, POSE, **kw).fit(X[i], lengths=[20, 20]) for i in range(2)]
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


# ---------------------------------------------------------------------- RiemannianTPGMM
POSE2 = Product(Euclidean(1), Euclidean(2), Sphere3())


def pose_demos(seed: int, n_demos: int = 3, n_steps: int = 12):
    """Demonstrations (time, planar position, orientation) between two frames per
    demonstration (a pose each: origin and rotation of the position, a quaternion): the
    orientation follows frame 1, the position moves from frame 1 to frame 2. Returns X
    (n_demos * n_steps, 7), the frames' origins b (n_demos, 2, 7) and maps A (n_demos, 2, 3, 3)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, n_steps, dtype=D64)
    S3 = Sphere3()
    local_q = S3.exp(t[:, None] * torch.tensor([0.4, -0.2, 0.3], dtype=D64), S3.identity(D64))
    X, b, A = [], [], []
    for _ in range(n_demos):
        qs = torch.randn(2, 4, generator=g, dtype=D64)
        qs = qs / qs.norm(dim=-1, keepdim=True)
        ps = torch.randn(2, 2, generator=g, dtype=D64)
        c, s = torch.cos(ps[:, 0]), torch.sin(ps[:, 0])
        R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
        p = (1 - t[:, None]) * (torch.stack([1 - t, 0.2 * t], -1) @ R[0].T + ps[0]) + t[:, None] * ps[1] \
            + 0.01 * torch.randn(n_steps, 2, generator=g, dtype=D64)
        from torch_tpgmm.manifolds import quaternion as Q
        q = Q.multiply(qs[0], S3.exp(0.02 * torch.randn(n_steps, 3, generator=g, dtype=D64), local_q))
        X.append(torch.cat([t[:, None], p, q], -1))
        b.append(torch.cat([torch.zeros(2, 1, dtype=D64), ps, qs], -1))
        A.append(torch.stack([torch.block_diag(torch.ones(1, 1, dtype=D64), R[j]) for j in range(2)]))
    return torch.cat(X), torch.stack(b), torch.stack(A)


def pose_batch(n_members: int = 3):
    parts = [pose_demos(s) for s in range(n_members)]
    return tuple(torch.stack(p) for p in zip(*parts))  # X (B, N, 7), b (B, M, 2, 7), A (B, M, 2, 3, 3)


def max_tp_difference(batched, separate) -> float:
    out = 0.0
    for i, m in enumerate(separate):
        for a, b in ((batched.weights[i], m.weights), (batched.means[i], m.means),
                     (batched.covariances[i], m.covariances)):
            out = max(out, float((a - b).abs().max()))
    return out


@pytest.mark.parametrize("e_step,init", [("thesis", "kbins"), ("tensor", "random"), ("tensor", "kmeans")])
def test_batched_tpgmm_equals_separate_fits(e_step, init):
    from torch_tpgmm.manifolds import ManifoldFrames, RiemannianTPGMM
    X, b, A = pose_batch(2)
    lengths = [12] * 3
    kw = dict(e_step=e_step, init=init, random_state=4, tol=1e-5)
    batched = RiemannianTPGMM(2, 2, POSE2, batch_shape=(2,), **kw).fit(X, ManifoldFrames(POSE2, b, A), lengths=lengths)
    separate = [RiemannianTPGMM(2, 2, POSE2, **kw).fit(X[i], ManifoldFrames(POSE2, b[i], A[i]), lengths=lengths)
                for i in range(2)]
    assert max_tp_difference(batched, separate) < 1e-10
    assert batched.n_iter_.tolist() == [m.n_iter_ for m in separate]
    if e_step == "tensor":  # the exact score needs the products, never run by these fits (they may stall at 64 eps)
        return
    score = batched.score(X, ManifoldFrames(POSE2, b, A), lengths=lengths)
    want = [m.score(X[i], ManifoldFrames(POSE2, b[i], A[i]), lengths=lengths) for i, m in enumerate(separate)]
    assert torch.allclose(score, torch.tensor(want, dtype=D64), rtol=0, atol=1e-10)


def test_batched_tpgmm_fixed_frames_and_refusals():
    from torch_tpgmm.manifolds import ManifoldFrames, RiemannianTPGMM
    X, b, A = pose_batch(2)
    fixed = ManifoldFrames(POSE2, b[:, 0], A[:, 0])  # (2,): one fixed frame pair per member
    batched = RiemannianTPGMM(2, 2, POSE2, batch_shape=(2,), max_iter=15).fit(X, fixed)
    separate = [RiemannianTPGMM(2, 2, POSE2, max_iter=15).fit(X[i], ManifoldFrames(POSE2, b[i, 0], A[i, 0]))
                for i in range(2)]
    assert max_tp_difference(batched, separate) < 1e-10
    with pytest.raises(ValueError, match="frames.*batch_shape"):
        RiemannianTPGMM(2, 2, POSE2, batch_shape=(3,)).fit(X[:1].expand(3, -1, -1), fixed)
    with pytest.raises(ValueError, match="X.*batch_shape"):
        RiemannianTPGMM(2, 2, POSE2).fit(X, fixed)
    with pytest.raises(ValueError, match="batch_shape"):
        batched.regress(X[0, :3, :1], ManifoldFrames(POSE2, b[0, 0], A[0, 0]), [0], list(range(1, 7)))
    with pytest.raises(ValueError, match="batch_shape"):
        batched.product_parameters(fixed)
