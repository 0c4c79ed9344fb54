"""k-means++ initialisation: quality against scikit-learn's KMeans, batching, arguments."""
from __future__ import annotations

import pytest
import torch

from torch_tpgmm.mixtures import initialisation as initialisers


def _blobs(N, D, seed=0, scale=6.0):
    g = torch.Generator().manual_seed(seed)
    centres = scale * torch.randn(4, D, generator=g, dtype=torch.float64)
    return centres[torch.randint(0, 4, (N,), generator=g)] + torch.randn(N, D, generator=g, dtype=torch.float64)


def _inertia(X, R):
    C = (R.transpose(-1, -2) @ X) / R.sum(-2).clamp_min(1).unsqueeze(-1)
    return float(((X - R @ C) ** 2).sum())


def test_kmeans_matches_sklearn_inertia():
    sklearn = pytest.importorskip("sklearn.cluster")
    X = _blobs(5000, 3)
    R = initialisers.kmeans(X, 4, random_state=torch.Generator().manual_seed(0))
    assert R.shape == (5000, 4) and bool(((R == 0) | (R == 1)).all()) and bool((R.sum(-1) == 1).all())
    ref = sklearn.KMeans(4, init="k-means++", n_init=5, random_state=0).fit(X.numpy()).inertia_
    assert _inertia(X, R) <= 1.001 * ref  # well-separated blobs: the optimum, as sklearn's best of 5


def test_kmeans_plusplus_seeds_are_datapoints_and_spread():
    X = _blobs(2000, 2, seed=1)
    C = initialisers.kmeans_plusplus(X, 4, torch.Generator().manual_seed(0))
    assert C.shape == (4, 2)
    assert bool((torch.cdist(C, X).amin(-1) == 0).all())  # every seed is a datapoint
    # greedy k-means++ puts one seed in each well-separated blob
    labels = torch.cdist(X, C).argmin(-1)
    assert len(set(labels.tolist())) == 4


def test_kmeans_batched_members_reach_sklearn_inertia():
    sklearn = pytest.importorskip("sklearn.cluster")
    # well-separated blobs (k-means++ may pair two close blobs of _blobs(seed=1) otherwise)
    X = torch.stack([_blobs(800, 3, seed=s, scale=12.0) for s in range(3)])
    R = initialisers.kmeans(X, 4, random_state=torch.Generator().manual_seed(0))
    assert R.shape == (3, 800, 4)
    for b in range(3):
        ref = sklearn.KMeans(4, init="k-means++", n_init=5, random_state=0).fit(X[b].numpy()).inertia_
        assert _inertia(X[b], R[b]) <= 1.001 * ref, b


def test_kmeans_identical_points_and_bad_tol():
    X = torch.ones(50, 2, dtype=torch.float64)
    R = initialisers.kmeans(X, 3, random_state=torch.Generator().manual_seed(0))
    assert R.shape == (50, 3) and bool((R.sum(-1) == 1).all())
    with pytest.raises(ValueError, match="tol"):
        initialisers.kmeans(_blobs(100, 2), 3, tol=-1.0)


@pytest.mark.parametrize("K", [2, 3, 10])
def test_kmeans_same_result_with_any_workspace_and_memory_bound(K):
    """K = 10, D = 3: the output doubles as the workspace; K = 2, 3: a separate workspace.
    A tiny memory bound (many chunks; the candidates' distances recomputed instead of kept)
    gives the same seeds and the same assignments."""
    import torch_tpgmm as tg
    X = torch.stack([_blobs(3000, 3, seed=s) for s in range(2)])
    R = initialisers.kmeans(X, K, random_state=torch.Generator().manual_seed(5))
    C = initialisers.kmeans_plusplus(X, K, torch.Generator().manual_seed(5))
    old = tg.set_max_memory(1 << 12)
    try:
        R_small = initialisers.kmeans(X, K, random_state=torch.Generator().manual_seed(5))
        C_small = initialisers.kmeans_plusplus(X, K, torch.Generator().manual_seed(5))
    finally:
        tg.set_max_memory(old)
    assert torch.equal(R, R_small) and torch.equal(C, C_small)
    # the one-hot output holds no leftover of the workspace
    assert bool(((R == 0) | (R == 1)).all()) and bool((R.sum(-1) == 1).all())
    # the seeds are datapoints of their own batch member
    assert bool((C.unsqueeze(-2) == X.unsqueeze(-3)).all(-1).any(-1).all())


def test_kmeans_float32_stays_float32():
    X = _blobs(2000, 3).float()
    R = initialisers.kmeans(X, 10, random_state=torch.Generator().manual_seed(0))
    assert R.dtype == torch.float32 and bool((R.sum(-1) == 1).all())
    assert initialisers.kmeans_plusplus(X, 4, torch.Generator().manual_seed(0)).dtype == torch.float32
