"""Riemannian manifolds for orientations: exp/log maps, parallel transport, Fréchet means,
Gaussians and Gaussian mixtures on manifolds, and their task-parameterized version.

    import torch_tpgmm as tg
    M = tg.manifolds.Product(tg.manifolds.Euclidean(1), tg.manifolds.Euclidean(3), tg.manifolds.Sphere3())
    gmm = tg.RiemannianGMM(5, M, random_state=0).fit(X)           # X (N, 8): time, position, quaternion
    q, cov = gmm.regress(t, input_dims=[0], output_dims=[1, 2, 3, 4, 5, 6, 7])

Methods beyond the thesis: Zeestraten, Havoutis, Silvério, Calinon & Caldwell, "An approach
for imitation learning on Riemannian manifolds", IEEE RA-L 2017 (and riepybdlib). Quaternions
are ``(w, x, y, z)``; see :mod:`torch_tpgmm.manifolds.quaternion`.
"""
from . import quaternion
from .spaces import Euclidean, Manifold, Product, Sphere3, from_spec
from .gaussian import component_log_prob, gmr, log_prob, product, sample
from .gmm import RiemannianGMM
from .tpgmm import ManifoldFrames, RiemannianTPGMM

__all__ = ["Manifold", "Euclidean", "Sphere3", "Product", "from_spec", "quaternion", "RiemannianGMM",
           "RiemannianTPGMM", "ManifoldFrames", "log_prob", "component_log_prob", "sample", "product", "gmr"]
