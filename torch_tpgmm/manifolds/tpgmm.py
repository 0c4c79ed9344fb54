"""Task-parameterized GMM on a manifold: frames that act on positions by ``A z + b`` and on
orientations by the quaternion product (Zeestraten et al., RA-L 2017, TP-GMM on Riemannian
manifolds; thesis (3.1)-(3.9), (4.1)-(4.6) for the Euclidean case).

**Frames** (:class:`ManifoldFrames`). A frame ``j`` is an origin ``b_j``, a point of the
manifold, and a linear map ``A_j`` on the Euclidean coordinates (all of them jointly, e.g.
``blockdiag(1, R)`` for time and position). It maps local points to global ones factor by
factor: Euclidean coordinates ``x_E = A_j z_E + b_{j,E}``, each quaternion ``x_q = b_{j,q} z_q``
(left Hamilton product). Its push-forward on tangent vectors is ``J_j = A_j`` on the
Euclidean coordinates and the identity on each orientation's body coordinates
(``Log_{b mu}(b z) = Log_mu(z)``), so a local Gaussian ``N_M(Z^mu, Z^Sigma)`` maps *exactly*
to ``N_M(frame_j(Z^mu), J_j Z^Sigma J_j^T)``. Projection into a frame is the inverse map
(``A_j^{-1}(x_E - b_{j,E})`` by a solve; ``b_{j,q}* x_q``).

**Model**: local parameters ``Z^mu_{j,k}`` (points) and ``Z^Sigma_{j,k}`` (tangent covariances,
Cholesky-parameterised), priors ``pi_k``. Component ``k`` at a datapoint / time step is the
product over the observed frames of the transformed local Gaussians, computed by the
iterative product on the manifold (:func:`torch_tpgmm.manifolds.gaussian.product`).

**EM** (the library's one driver):

- ``e_step="thesis"`` (3.4)/(4.4): responsibilities from the product Gaussian in global
  coordinates (exact product log-likelihood, recorded in ``log_likelihood_history_``);
- ``e_step="tensor"``: from ``prod_j N_M(z_{n,j} | Z^mu_{j,k}, Z^Sigma_{j,k})`` on the local
  projections ``z_{n,j}`` (PbDlib's tensor GMM);
- M-step (3.5)-(3.6) / (4.5)-(4.6): for every frame, the responsibilities restricted to the
  datapoints where it is observed, ``N_{j,k} = sum_n m_{n,j} gamma_nk + 10 eps``, the Karcher
  mean of the local projections and the tangent covariance at it ``+ reg_covar I``;
  ``pi_k = (sum_n gamma_nk + 10 eps) / N``.

On ``Euclidean(D)`` every step is that of :class:`torch_tpgmm.TPGMM`, so both fit the same
model to rounding. TP-GMR (3.8)-(3.9) is GMR on the manifold
(:func:`~torch_tpgmm.manifolds.gaussian.gmr`) of each step's product.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import check_batch_shape, check_parameter_shapes, check_parameters, check_positive_int, check_tensor
from ..mixtures import initialisation as initialisers
from ..mixtures.base import scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..mixtures.frames import Frames
from ..mixtures.gmm import CholeskyMixtureParameters
from ..mixtures.gmr import check_covariance
from . import gaussian as MG
from . import quaternion as Q
from .gmm import ManifoldMixture, RiemannianGMM
from .spaces import MEAN_MAX_ITER, Euclidean, Manifold, Product, Sphere3, default_tol, from_spec

__all__ = ["ManifoldFrames", "RiemannianTPGMM"]


class ManifoldFrames:
    """P candidate frames on a manifold, possibly moving and partially observed (module docstring).

    Leading dimensions ``...`` index datapoints or time steps (``()``: fixed frames).

    Parameters
    ----------
    manifold : Manifold or list
        The data's manifold (``Euclidean``, ``Sphere3`` or a ``Product`` of them), or its spec.
    b : Tensor (..., P, n)
        The frames' origins, points of the manifold (unit quaternions ``(w, x, y, z)`` in the
        orientation coordinates); may be NaN where unobserved.
    A : Tensor (..., P, d_E, d_E) or None, default None
        The linear part on the ``d_E`` Euclidean coordinates (in their order in the points), or
        None (identity); invertible where observed.
    mask : Tensor (..., P) of bool, or None, default None
        True where the frame is observed (default: all).
    validate : bool, default True
        Check the arguments (internal callers pass False for frames built correctly).

    Raises
    ------
    ValueError
        Naming the argument: wrong shapes, non-finite or singular ``A``, origins off the manifold
        where observed, or a step with no observed frame.
    """

    def __init__(self, manifold, b: Tensor, A: Tensor | None = None, mask: Tensor | None = None,
                 validate: bool = True):
        self.manifold = M = from_spec(manifold)
        b = check_tensor(b, "b", finite=False)
        if b.dim() < 2 or b.shape[-1] != M.ambient_dim:
            raise ValueError(f"b: expected (..., P, {M.ambient_dim}) frame origins, got {tuple(b.shape)}")
        P = b.shape[-2]
        self._e_amb = [a0 + k for a, a0, _ in M.atoms if isinstance(a, Euclidean) for k in range(a.dim)]
        self._e_tan = [t0 + k for a, _, t0 in M.atoms if isinstance(a, Euclidean) for k in range(a.dim)]
        self._spheres = [(a0, t0) for a, a0, t0 in M.atoms if isinstance(a, Sphere3)]
        dE = len(self._e_amb)
        if mask is None:
            mask = torch.ones(b.shape[:-1], dtype=torch.bool, device=b.device)
        mask = torch.as_tensor(mask, device=b.device)
        if mask.dtype != torch.bool or mask.shape[-1:] != (P,):
            raise ValueError(f"mask: expected a bool tensor (..., {P}), got {mask.dtype} {tuple(mask.shape)}")
        if A is None:
            A = torch.eye(dE, dtype=b.dtype, device=b.device).expand(*b.shape[:-1], dE, dE)
        else:
            A = check_tensor(A, "A", finite=False)
            if dE == 0:
                raise ValueError("A: the manifold has no Euclidean coordinates; give A=None")
            if A.dim() < 3 or A.shape[-3:] != (P, dE, dE):
                raise ValueError(f"A: expected (..., {P}, {dE}, {dE}) (the Euclidean coordinates), got {tuple(A.shape)}")
        try:
            batch = torch.broadcast_shapes(b.shape[:-2], A.shape[:-3], mask.shape[:-1])
        except RuntimeError:
            raise ValueError(f"b, A, mask: leading shapes {tuple(b.shape[:-2])}, {tuple(A.shape[:-3])}, "
                             f"{tuple(mask.shape[:-1])} do not broadcast") from None
        self.mask = mask.expand(*batch, P)
        b = b.expand(*batch, P, M.ambient_dim)
        A = A.to(dtype=b.dtype).expand(*batch, P, dE, dE)
        if validate and self.mask.numel() and not bool(self.mask.any(-1).all()):
            raise ValueError("mask: some datapoints/time steps have no observed frame")
        ident = M.identity(dtype=b.dtype, device=b.device)
        b = torch.where(self.mask.unsqueeze(-1), b, ident)  # never read where unobserved
        if validate:
            if not bool(torch.isfinite(b).all()):
                raise ValueError("b: contains NaN or Inf where the frame is observed")
            b = M.check_points(b, "b")
        self.b = b
        # the Euclidean part is an ordinary Frames (its validation and solves)
        self.euclidean = Frames(A, b[..., self._e_amb], self.mask, validate=validate) if dE else None

    @classmethod
    def from_frames(cls, frames: Frames) -> "ManifoldFrames":
        """The frames of a Euclidean TP-GMM on ``Euclidean(D)``.

        Parameters
        ----------
        frames : Frames
            With square ``A``.

        Returns
        -------
        ManifoldFrames

        Raises
        ------
        ValueError
            If ``frames`` is not a ``Frames`` with square ``A``.
        """
        if not isinstance(frames, Frames) or frames.n_features != frames.local_features:
            raise ValueError("frames: expected a torch_tpgmm.Frames with square A")
        return cls(Euclidean(frames.n_features), frames.b, frames.A, frames.mask, validate=False)

    @classmethod
    def from_poses(cls, position: Tensor, orientation: Tensor, n_leading: int = 1,
                   mask: Tensor | None = None) -> "ManifoldFrames":
        """Frames of object poses on ``Product(Euclidean(n_leading), Euclidean(3), Sphere3())``.

        E.g. time, position, orientation: ``A = blockdiag(I_{n_leading}, R(q))``, ``b = (0, p, q)``, the
        form of :meth:`torch_tpgmm.Frames.from_poses` with the orientation acting by the quaternion
        product.

        Parameters
        ----------
        position : Tensor (..., P, 3)
            Positions.
        orientation : Tensor (..., P, 4)
            Unit quaternions ``(w, x, y, z)`` (PyBullet's ``(x, y, z, w)``: convert with
            :func:`~torch_tpgmm.manifolds.quaternion.from_xyzw`).
        n_leading : int, default 1
            Leading Euclidean coordinates passed through (e.g. time).
        mask : Tensor (..., P) of bool, or None, default None
            Observed frames.

        Returns
        -------
        ManifoldFrames

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        position = check_tensor(position, "position", finite=False)
        orientation = check_tensor(orientation, "orientation", dtype=position.dtype, device=position.device,
                                   finite=False)
        if position.shape[-1] != 3 or orientation.shape[-1] != 4 or position.dim() < 2:
            raise ValueError(f"position, orientation: expected (..., P, 3) and (..., P, 4), got "
                             f"{tuple(position.shape)} and {tuple(orientation.shape)}")
        n_leading = check_positive_int(n_leading, "n_leading", allow_zero=True)
        batch = torch.broadcast_shapes(position.shape[:-1], orientation.shape[:-1])
        kw = dict(dtype=position.dtype, device=position.device)
        R = Q.to_rotation_matrix(torch.nan_to_num(orientation)).expand(*batch, 3, 3)
        A = torch.zeros(*batch, n_leading + 3, n_leading + 3, **kw)
        A[..., range(n_leading), range(n_leading)] = 1.0
        A[..., n_leading:, n_leading:] = R
        b = torch.cat([torch.zeros(*batch, n_leading, **kw), position.expand(*batch, 3), orientation.expand(*batch, 4)],
                      -1)
        factors = ([Euclidean(n_leading)] if n_leading else []) + [Euclidean(3), Sphere3()]
        return cls(Product(*factors), b, A, mask)

    # ------------------------------------------------------------------ shape info
    @property
    def n_frames(self) -> int:
        """Number P of frames."""
        return self.b.shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        """The leading dimensions ``...``."""
        return self.b.shape[:-2]

    @property
    def dtype(self) -> torch.dtype:
        """The frames' dtype."""
        return self.b.dtype

    def __repr__(self) -> str:
        return (f"ManifoldFrames({self.manifold!r}, batch_shape={tuple(self.batch_shape)}, n_frames={self.n_frames}, "
                f"observed={int(self.mask.sum())}/{self.mask.numel()})")

    def _new(self, b: Tensor, A: Tensor | None, mask: Tensor) -> "ManifoldFrames":
        return ManifoldFrames(self.manifold, b, A, mask, validate=False)

    def __getitem__(self, index) -> "ManifoldFrames":
        """Index the leading (datapoint / time) dimensions."""
        if not self.batch_shape:
            raise IndexError("ManifoldFrames without leading dimensions cannot be indexed")
        A = self.euclidean.A[index] if self.euclidean is not None else None
        return self._new(self.b[index], A, self.mask[index])

    def expand(self, *batch_shape: int) -> "ManifoldFrames":
        """Broadcast to leading dimensions ``batch_shape``.

        Parameters
        ----------
        *batch_shape : int
            The new leading dimensions.

        Returns
        -------
        ManifoldFrames
        """
        P, n = self.b.shape[-2:]
        A = self.euclidean.A.expand(*batch_shape, *self.euclidean.A.shape[-3:]) if self.euclidean is not None else None
        return self._new(self.b.expand(*batch_shape, P, n), A, self.mask.expand(*batch_shape, P))

    # ------------------------------------------------------------------ the action
    def _assemble(self, euclid: Tensor | None, quats: list[Tensor]) -> Tensor:
        """Points from their Euclidean coordinates (..., d_E) and quaternions, in atom order."""
        parts, e, s = [], 0, 0
        for a, _, _ in self.manifold.atoms:
            if isinstance(a, Euclidean):
                parts.append(euclid[..., e:e + a.dim])
                e += a.dim
            else:
                parts.append(quats[s])
                s += 1
        batch = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
        return torch.cat([p.expand(*batch, p.shape[-1]) for p in parts], -1)

    def project(self, x: Tensor) -> Tensor:
        """Points seen from every frame (the identity where unobserved).

        Parameters
        ----------
        x : Tensor (..., n)
            Global points.

        Returns
        -------
        Tensor (..., P, n)
        """
        x = torch.as_tensor(x, dtype=self.dtype, device=self.b.device)
        e = self.euclidean.project(x[..., self._e_amb]) if self.euclidean is not None else None
        quats = [Q.multiply(Q.conjugate(self.b[..., a0:a0 + 4]), x[..., a0:a0 + 4].unsqueeze(-2))
                 for a0, _ in self._spheres]
        z = self._assemble(e, quats)
        return torch.where(self.mask.unsqueeze(-1), z, self.manifold.identity(dtype=z.dtype, device=z.device))

    def to_global(self, z: Tensor) -> Tensor:
        """Local points to global ones, frame by frame.

        Parameters
        ----------
        z : Tensor (..., P, n)
            Local points.

        Returns
        -------
        Tensor (..., P, n)
        """
        e = self.euclidean.to_global(z[..., self._e_amb]) if self.euclidean is not None else None
        quats = [Q.multiply(self.b[..., a0:a0 + 4], z[..., a0:a0 + 4]) for a0, _ in self._spheres]
        return self._assemble(e, quats)

    def jacobian(self) -> Tensor:
        """The push-forward ``J_j`` on tangent vectors.

        ``A`` on the Euclidean coordinates, the identity on the orientations' body coordinates.

        Returns
        -------
        Tensor (..., P, d, d)
        """
        d = self.manifold.dim
        J = torch.zeros(*self.b.shape[:-1], d, d, dtype=self.dtype, device=self.b.device)
        if self.euclidean is not None:
            idx = torch.as_tensor(self._e_tan, device=self.b.device)
            J[..., idx[:, None], idx[None, :]] = self.euclidean.safe_A()
        for _, t0 in self._spheres:
            J[..., range(t0, t0 + 3), range(t0, t0 + 3)] = 1.0
        return J

    def transform(self, means: Tensor, covariances: Tensor) -> tuple[Tensor, Tensor]:
        """Local Gaussians to global ones: ``frame_j(Z^mu)`` and ``J_j Z^Sigma J_j^T``.

        Parameters
        ----------
        means : Tensor (..., P, K, n)
            Local means.
        covariances : Tensor (..., P, K, d, d)
            Local tangent-space covariances.

        Returns
        -------
        means : Tensor (..., P, K, n)
        covariances : Tensor (..., P, K, d, d)
        """
        mu = self._to_global_k(means)
        J = self.jacobian().unsqueeze(-3)  # (..., P, 1, d, d)
        return mu, G.symmetrize(J @ covariances @ J.transpose(-1, -2))

    def _to_global_k(self, means: Tensor) -> Tensor:
        """:meth:`to_global` of K points per frame: (..., P, K, n) -> (..., P, K, n)."""
        e = None
        if self.euclidean is not None:
            A, b = self.euclidean.safe_A().unsqueeze(-3), self.euclidean.safe_b().unsqueeze(-2)
            e = (A @ means[..., self._e_amb].unsqueeze(-1)).squeeze(-1) + b
        quats = [Q.multiply(self.b[..., a0:a0 + 4].unsqueeze(-2), means[..., a0:a0 + 4]) for a0, _ in self._spheres]
        return self._assemble(e, quats)


def _as_frames(manifold: Manifold, frames, name: str = "frames") -> ManifoldFrames:
    if isinstance(frames, Frames) and isinstance(manifold, Euclidean):
        frames = ManifoldFrames.from_frames(frames)
    if not isinstance(frames, ManifoldFrames):
        raise ValueError(f"{name}: expected a torch_tpgmm.manifolds.ManifoldFrames, got {type(frames).__name__}")
    if frames.manifold != manifold:
        raise ValueError(f"{name}: frames on {frames.manifold!r}, the model is on {manifold!r}")
    return frames


class RiemannianTPGMM(ManifoldMixture, CholeskyMixtureParameters, nn.Module):
    """Task-parameterized GMM on a manifold (module docstring).

    Parameters of the module: ``logits (*b, K)``, local ``means (*b, P, K, n)`` (points),
    ``raw_scale_tril (*b, P, K, d, d)``.

    Parameters
    ----------
    n_components : int
        K.
    n_frames : int
        P.
    manifold : Manifold or list
        The data's manifold, or its spec.
    e_step : {"thesis", "tensor"}, default "thesis"
        The thesis's E-step (3.4) or PbDlib's tensor E-step (``docs/em.md``).
    init : {"kbins", "kmeans", "random", "none"}, default "kbins"
        As :class:`~torch_tpgmm.manifolds.RiemannianGMM` (``"kmeans"`` clusters the stacked local
        embeddings :meth:`Manifold.embed`, standardised; ``"none"``: warm start).
    max_iter : int, default 500
        EM iterations at most.
    tol : float, default 1e-6
        EM tolerance on the mean log-likelihood per datapoint.
    reg_covar : float, default 1e-6
        Added to every local covariance after each M-step.
    n_init : int, default 1
        EM restarts; the best run is kept.
    n_iter_no_change : int, default 20
        Stop when the best log-likelihood has not improved by ``tol`` for this many iterations.
    keep : {"best", "last"}, default "best"
        Which EM iterate the fit returns (the rule of :mod:`torch_tpgmm.mixtures.em`).
    random_state : None, int or torch.Generator, default None
        The initialiser's randomness. With a ``batch_shape`` an int seeds every member's own
        generator (:func:`~torch_tpgmm.mixtures.initialisation.member_generators`).
    progress : bool, default False
        Show a progress bar.
    mean_max_iter : int, default 100
        Karcher iterations.
    mean_tol : float or None, default None
        Their stopping threshold (default ``64 eps``).
    batch_shape : sequence of int, default ()
        Leading dimensions ``b`` of independent models, fitted in one call by ``fit(X (*b, N, n),
        frames (*b, ...))``: batched E-step (the products or the local densities of every
        member), Karcher means that stop per member, batched covariances; each member stops on
        its own (frozen once converged), so a batched fit equals separate fits. ``log_prob`` and
        ``score`` take a batch; ``product_parameters``, ``product`` and ``regress`` take one
        model (a ``ValueError`` naming ``batch_shape``), ``from_parameters`` builds one.
    dtype : torch.dtype or None, default None
    device : torch.device or None, default None

    Raises
    ------
    ValueError
        Naming the argument, on an invalid hyperparameter.
    """

    _structural_params = ("n_components", "n_frames", "manifold", "batch_shape")
    _em_desc = "Riemannian TP-GMM EM"

    def __init__(self, n_components: int, n_frames: int, manifold, *, e_step: str = "thesis", init: str = "kbins",
                 max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6, n_init: int = 1,
                 n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best", random_state=None,
                 progress: bool = False, mean_max_iter: int = MEAN_MAX_ITER, mean_tol: float | None = None,
                 batch_shape: Sequence[int] = (), dtype=None, device=None):
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["n_frames"] = check_positive_int(params["n_frames"], "n_frames")
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        b = self.batch_shape
        self._register_parameters((*b, self.n_components), (*b, self.n_frames, self.n_components), dtype, device)

    @classmethod
    def from_parameters(cls, manifold, weights: Tensor, means: Tensor, covariances: Tensor, **hyperparameters
                        ) -> "RiemannianTPGMM":
        """A model from its parameters.

        Parameters
        ----------
        manifold : Manifold or list
            The manifold, or its spec.
        weights : Tensor (K,)
            Mixture weights.
        means : Tensor (P, K, n)
            Local means (points).
        covariances : Tensor (P, K, d, d)
            Local tangent-space covariances.
        **hyperparameters
            Constructor arguments.

        Returns
        -------
        RiemannianTPGMM

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        manifold = from_spec(manifold)
        weights, means, covariances = check_parameters(weights, means, covariances)
        if means.dim() != 3:
            raise ValueError(f"means: expected (P, K, {manifold.ambient_dim}), got {tuple(means.shape)}")
        means = manifold.check_points(means, "means")
        P, K, d = means.shape[0], means.shape[1], manifold.dim
        check_parameter_shapes(weights, covariances, (K,), (P, K, d, d))
        model = cls(K, P, manifold, dtype=means.dtype, device=means.device, **hyperparameters)
        return model.set_parameters(weights.log(), means, G.cholesky(covariances, "covariances"))

    def _tol(self, dtype) -> float:
        return default_tol(dtype) if self.mean_tol is None else self.mean_tol

    # ------------------------------------------------------------------ products
    def _check_frames(self, frames, name: str = "frames") -> ManifoldFrames:
        frames = _as_frames(self._manifold, frames, name)
        if frames.n_frames != self.n_frames:
            raise ValueError(f"{name}: has {frames.n_frames} frames, the model {self.n_frames}")
        if frames.dtype != self.dtype:
            raise ValueError(f"{name}: dtype {frames.dtype} does not match the model's {self.dtype}")
        return frames

    def _products(self, frames: ManifoldFrames, means: Tensor, scale_tril: Tensor) -> tuple[Tensor, Tensor]:
        """Per entry of ``frames`` (*T) and component: the product over the observed frames,
        means (*T, K, n), covariances (*T, K, d, d). For a batch, ``means (*b, P, K, n)`` and
        frames ``(*b, G)`` give ``(*b, G, K, ...)``."""
        L = scale_tril
        if means.dim() > 3:  # a batch of models: one product per member and entry of its frames
            means, L = means.unsqueeze(-4), L.unsqueeze(-5)
        mu_g, cov_g = frames.transform(means, L @ L.transpose(-1, -2))  # (*T, P, K, ...)
        mu_g, cov_g = mu_g.transpose(-2, -3), cov_g.transpose(-3, -4)  # (*T, K, P, ...)
        mask = frames.mask.unsqueeze(-2).expand(*mu_g.shape[:-1])  # (*T, K, P)
        return MG.product(self._manifold, mu_g, cov_g, mask, max_iter=self.mean_max_iter, tol=self._tol(mu_g.dtype))

    def product_parameters(self, frames) -> tuple[Tensor, Tensor, Tensor]:
        """The per-step mixture (3.1)-(3.3) / (4.1)-(4.3) on the manifold. Differentiable.

        Parameters
        ----------
        frames : ManifoldFrames or Frames
            Leading dimensions ``(*T)``.

        Returns
        -------
        weights : Tensor (K,)
        means : Tensor (*T, K, n)
        covariances : Tensor (*T, K, d, d)
        """
        self._check_fitted("product")
        self._single("product_parameters")
        frames = self._check_frames(frames)
        mean, cov = self._products(frames, self.means, self.scale_tril)
        return self.weights, mean, cov

    def product(self, frames) -> RiemannianGMM:
        """:meth:`product_parameters` as a :class:`RiemannianGMM` with ``batch_shape`` the frames' leading dimensions.

        Parameters
        ----------
        frames : ManifoldFrames or Frames
            Leading dimensions ``(*T)``.

        Returns
        -------
        RiemannianGMM
        """
        w, mu, cov = self.product_parameters(frames)
        return RiemannianGMM.from_parameters(self._manifold, w.expand(*mu.shape[:-1]), mu, cov)

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_weights: bool = False):
        """TP-GMR (3.8)-(3.9) on the manifold: GMR of each step's product.

        Parameters
        ----------
        x_in : Tensor (T, n_I)
            Points of the input coordinates.
        frames : ManifoldFrames or Frames
            Leading dimensions ``(T,)`` (moving) or ``()`` (fixed).
        input_dims : sequence of int
            Ambient indices of the inputs.
        output_dims : sequence of int
            Ambient indices of the outputs.
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator.
        return_weights : bool, default False
            Also return the GMR weights.

        Returns
        -------
        mean : Tensor (T, n_O)
            Points.
        covariance : Tensor (T, d_O, d_O)
            In the tangent space at them.
        weights : Tensor (T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            If ``x_in`` does not match the frames' leading shape.
        """
        self._check_fitted("regress")
        self._single("regress")
        check_covariance(covariance)
        frames = self._check_frames(frames)
        x_in = check_tensor(x_in, "x_in", self.dtype, self.means.device)
        if frames.batch_shape and tuple(frames.batch_shape) != tuple(x_in.shape[:-1]):
            raise ValueError(f"x_in: leading shape {tuple(x_in.shape[:-1])} does not match frames' "
                             f"{tuple(frames.batch_shape)}")

        def run():
            _, mu, cov = self.product_parameters(frames)
            return MG.gmr(self._manifold, self.log_weights, mu, cov, x_in, input_dims, output_dims, covariance,
                          return_weights, max_iter=self.mean_max_iter, tol=self.mean_tol)

        if G.records_autograd(self.logits, self.means, self.raw_scale_tril, x_in, frames.b,
                              getattr(frames.euclidean, "A", None)):
            return run()
        with torch.inference_mode():
            out = run()
        return tuple(t.clone() for t in out)

    # ------------------------------------------------------------------ data
    def _observations(self, X: Tensor, frames: ManifoldFrames, lengths):
        """Per-datapoint frames index (N,), the frames (*b, G), projections Z (*b, N, P, n) and
        mask (*b, N, P); ``b`` the model's ``batch_shape``, the frames' leading dimensions
        ``(*b, ...)`` with ``...`` one of ``()``, ``(N,)``, ``(M,)`` (the index is shared by the
        members)."""
        nb = len(self.batch_shape)
        if nb:
            lead = (slice(None),) * nb
            if tuple(frames.batch_shape[:nb]) != tuple(self.batch_shape):
                raise ValueError(f"frames: leading shape {tuple(frames.batch_shape)} does not start with the model's "
                                 f"batch_shape={tuple(self.batch_shape)}")
            if len(frames.batch_shape) == nb:  # fixed frames per member: one entry each
                frames = frames[lead + (None,)]
                group = torch.zeros(X.shape[-2], dtype=torch.long, device=X.device)
            else:
                group = self._frame_index(X.shape[-2], frames.batch_shape[nb:], lengths, X.device)
            point = frames[lead + (group,)]  # (*b, N) frames of every datapoint
            return group, frames, point.project(X), point.mask
        N = X.shape[0]
        if len(frames.batch_shape) == 0:
            group, fr = torch.zeros(N, dtype=torch.long, device=X.device), frames.expand(1)
        else:
            group, fr = self._frame_index(N, frames.batch_shape, lengths, X.device), frames
        point = fr[group]  # (N,) frames of every datapoint
        return group, fr, point.project(X), point.mask

    @staticmethod
    def _frame_index(N: int, fb, lengths, device):
        """The frames of each of ``N`` datapoints, from frames of leading shape ``fb`` ``(N,)`` or
        ``(M,)`` (one per demonstration of ``lengths``): the index (N,) into them."""
        if len(fb) == 1 and fb[0] == N:
            return torch.arange(N, device=device)
        if len(fb) == 1 and lengths is not None and fb[0] == len(lengths):
            return initialisers.demo_index(lengths, device)
        raise ValueError(f"frames: leading shape {tuple(fb)} matches neither () nor N={N} datapoints nor the "
                         f"{len(lengths) if lengths is not None else 'unknown'} demonstrations in lengths")

    def _prepare(self, X, frames, lengths):
        self._check_fitted("log_prob")
        X = self._manifold.check_points(X, "X", dtype=self.dtype, device=self.means.device)
        self._check_x_shape(X)
        frames = self._check_frames(frames)
        if lengths is not None:
            lengths = initialisers.check_lengths(lengths, X.shape[-2])
        return X, self._observations(X, frames, lengths)

    def _check_x_shape(self, X: Tensor) -> None:
        """``X (*b, N, n)`` with ``b`` the model's ``batch_shape``, else a ValueError naming ``X``."""
        b, n = tuple(self.batch_shape), self._manifold.ambient_dim
        if X.dim() != len(b) + 2 or tuple(X.shape[:-2]) != b:
            raise ValueError(f"X: expected shape ({', '.join(map(str, b)) + ', ' if b else ''}N, {n}) for "
                             f"batch_shape={b}, got {tuple(X.shape)}")

    def _component_log_prob(self, X, obs, e_step: str, params) -> Tensor:
        """``log pi_k + log p_k(x_n)`` (*b, N, K) under the thesis's product (3.4) or the tensor E-step."""
        lw, mu, L = params
        group, fr, Z, mask = obs
        M = self._manifold
        if X.dim() > 2:  # a batch of models: the same steps with the members' leading dims
            lw = lw.unsqueeze(-2)
            if e_step == "tensor":
                lp = MG.component_log_prob(M, Z.transpose(-3, -2), mu, L)  # (*b, P, N, K)
                return lw + (lp * mask.transpose(-2, -1).unsqueeze(-1).to(lp.dtype)).sum(-3)
            prod_mu, prod_cov = self._products(fr, mu, L)  # (*b, G, K, n), (*b, G, K, d, d)
            L_g = G.cholesky(prod_cov, "product covariance")
            if prod_mu.shape[-3] == 1:
                return lw + MG.component_log_prob(M, X, prod_mu[..., 0, :, :], L_g[..., 0, :, :, :])
            return lw + MG.log_prob(M, X.unsqueeze(-2), prod_mu[..., group, :, :], L_g[..., group, :, :, :])
        if e_step == "tensor":
            lp = MG.component_log_prob(M, Z.transpose(0, 1), mu, L)  # (P, N, K)
            return lw + (lp * mask.transpose(0, 1).unsqueeze(-1).to(lp.dtype)).sum(0)
        prod_mu, prod_cov = self._products(fr, mu, L)  # (G, K, n), (G, K, d, d)
        L_g = G.cholesky(prod_cov, "product covariance")
        if prod_mu.shape[0] == 1:  # fixed frames: one product for every datapoint
            return lw + MG.component_log_prob(M, X, prod_mu[0], L_g[0])
        return lw + MG.log_prob(M, X.unsqueeze(-2), prod_mu[group], L_g[group])

    def log_prob(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """Exact log-density of each datapoint under its product model.

        Parameters
        ----------
        X : Tensor (N, n)
            Points of the manifold.
        frames : ManifoldFrames or Frames
            Leading dimensions ``()``, ``(N,)`` or ``(M,)`` (one per demonstration, with ``lengths``).
        lengths : sequence of int or None, default None
            Demonstration lengths.

        Returns
        -------
        Tensor (*b, N)
        """
        X, obs = self._prepare(X, frames, lengths)
        return G.logsumexp(self._component_log_prob(X, obs, "thesis", (self.log_weights, self.means, self.scale_tril)),
                           -1)

    def forward(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """:meth:`log_prob`: the exact log-density of each datapoint.

        Parameters
        ----------
        X : Tensor (N, n)
            Points of the manifold.
        frames : ManifoldFrames or Frames
            Leading dimensions ``()``, ``(N,)`` or ``(M,)`` (one per demonstration, with ``lengths``).
        lengths : sequence of int or None, default None
            Demonstration lengths.

        Returns
        -------
        Tensor (N,)
        """
        return self.log_prob(X, frames, lengths=lengths)

    def score(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> float:
        """Exact mean log-likelihood of the product model.

        Parameters
        ----------
        X : Tensor (N, n)
            Points of the manifold.
        frames : ManifoldFrames or Frames
            Leading dimensions ``()``, ``(N,)`` or ``(M,)`` (one per demonstration, with ``lengths``).
        lengths : sequence of int or None, default None
            Demonstration lengths.

        Returns
        -------
        float or Tensor (*b,)
            Detached (differentiate :meth:`log_prob` instead); a tensor for a batch of models.
        """
        lp = self.log_prob(X, frames, lengths=lengths)
        return scores(lp.mean(-1) if lp.dim() > 1 else lp.mean())

    # ------------------------------------------------------------------ EM
    def _m_step(self, Zt: Tensor, mask_t: Tensor, RT: Tensor, previous):
        """(3.5)-(3.6) / (4.5)-(4.6) on the manifold, every member of a batch at once.

        ``w_{jkn} = m_{nj} gamma_nk / N_{jk}``, ``N_{jk} = sum_n m_{nj} gamma_nk + 10 eps``;
        ``Z^mu_{jk}`` the ``w``-weighted Karcher mean of the local projections (each member's
        iteration stopping on its own), ``Z^Sigma_{jk} = sum_n w_{jkn} u u^T + reg_covar I`` with
        ``u = Log_{Z^mu_{jk}}(z_{nj})``; ``log pi_k = log(sum_n gamma_nk + 10 eps) - log N``.

        Parameters
        ----------
        Zt : Tensor (*b, P, N, n)
            Local projections.
        mask_t : Tensor (*b, P, N)
            Observed frames, as floats.
        RT : Tensor (*b, K, N)
            Responsibilities, transposed.
        previous : Tensor (*b, P, K, n) or None
            Start of the Karcher iterations.

        Returns
        -------
        log_weights : Tensor (*b, K)
        means : Tensor (*b, P, K, n)
        scale_tril : Tensor (*b, P, K, d, d)
        """
        M, N, members = self._manifold, RT.shape[-1], RT.dim() - 2
        eps = torch.finfo(RT.dtype).eps
        if members:
            w = RT.unsqueeze(-3) * mask_t.unsqueeze(-2)  # (*b, P, K, N): restricted to W_j
            nk = w.sum(-1) + 10 * eps
            w = w / nk.unsqueeze(-1)
            means = M._mean(Zt.unsqueeze(-3), w, previous, self.mean_max_iter, self._tol(RT.dtype), members)
            U = M.log(Zt.unsqueeze(-3), means.unsqueeze(-2))  # (*b, P, K, N, d)
        else:
            w = RT.unsqueeze(0) * mask_t.unsqueeze(1)  # (P, K, N): restricted to W_j
            nk = w.sum(-1) + 10 * eps
            w = w / nk.unsqueeze(-1)
            means = M._mean(Zt.unsqueeze(1), w, previous, self.mean_max_iter, self._tol(RT.dtype))  # (P, K, n)
            U = M.log(Zt.unsqueeze(1), means.unsqueeze(2))  # (P, K, N, d)
        cov = (U * w.unsqueeze(-1)).transpose(-1, -2) @ U + self.reg_covar * torch.eye(M.dim, dtype=RT.dtype,
                                                                                     device=RT.device)
        L = G.cholesky(cov, "covariances (increase reg_covar)")
        return (RT.sum(-1) + 10 * eps).log() - math.log(N), means, L

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> "RiemannianTPGMM":
        """Fit by EM (module docstring).

        Sets ``n_iter_``, ``converged_``, ``log_likelihood_history_``, ``best_log_likelihood_``,
        ``lower_bound_``.

        With ``batch_shape = b`` every member gets its own model from ``X[b]`` and ``frames[b]``,
        fitted in the same call and equal to the fit of its data alone (``n_iter_``,
        ``converged_`` then ``(*b,)`` tensors, the history ``(n_iter + 1, *b)``).

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold; ``b`` is the model's ``batch_shape``.
        frames : ManifoldFrames or Frames
            Leading dimensions ``(*b,)``, ``(*b, N)`` or ``(*b, M)`` (one per demonstration, with
            ``lengths``).
        lengths : sequence of int or None, default None
            Demonstration lengths (shared by the members).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the argument: points off the manifold, ``X`` or ``frames`` whose leading
            dimensions are not ``batch_shape``, frames that do not match, ...
        """
        M = self._manifold
        X = M.check_points(X, "X")
        self._check_x_shape(X)
        frames = _as_frames(M, frames)
        if frames.n_frames != self.n_frames:
            raise ValueError(f"frames: has {frames.n_frames} frames, the model {self.n_frames}")
        if frames.dtype != X.dtype:
            raise ValueError(f"frames: dtype {frames.dtype} does not match X's {X.dtype}")
        N, K = X.shape[-2], self.n_components
        if N < K:
            raise ValueError(f"X: {N} datapoints, need at least n_components={K}")
        if lengths is not None:
            lengths = initialisers.check_lengths(lengths, N)
        with torch.no_grad():
            obs = self._observations(X, frames, lengths)
        seen = obs[3].sum(-2).reshape(-1, self.n_frames).amin(0)  # (P,): the fewest observations over members
        if bool((seen == 0).any()):
            raise ValueError(f"frames: frame(s) {[j for j in range(self.n_frames) if int(seen[j]) == 0]} are never "
                             "observed in the demonstrations" + (" of some member" if self.batch_shape else ""))
        return self._fit_em((X, obs, lengths), X)

    def _em_prepare(self, data):
        X, obs, lengths = data
        _, _, Z, mask = obs
        Zt = Z.transpose(-3, -2).contiguous()  # (*b, P, N, n)
        generators = initialisers.member_generators(self.random_state, self.batch_shape.numel()) \
            if self.batch_shape else None
        return X, obs, lengths, Zt, mask.transpose(-2, -1).to(X.dtype), generators

    def _em_initial(self, state, generator):
        X, obs, lengths, Zt, mask_t, generators = state
        R = self._initial_responsibilities(Zt, obs[3], lengths, generator, generators)
        return self._m_step(Zt, mask_t, R.transpose(-2, -1).contiguous(), None)

    def _em_current(self, state):
        kw = dict(dtype=state[0].dtype, device=state[0].device)
        return self.log_weights.detach().to(**kw), self.means.detach().to(**kw), self.scale_tril.detach().to(**kw)

    def _em_e_step(self, state, params):
        lp = self._component_log_prob(state[0], state[1], self.e_step, params)  # (*b, N, K)
        ll = G.logsumexp(lp, -1, keepdim=True)
        resp = (lp - ll).clamp_min(G._EXP_FLOOR).exp()
        if lp.dim() > 2:
            return ll.squeeze(-1).mean(-1), (resp.transpose(-2, -1).contiguous(), params[1])
        return ll.mean(), (resp.transpose(0, 1).contiguous(), params[1])

    def _em_m_step(self, state, stats):
        RT, mu = stats
        return self._m_step(state[3], state[4], RT, mu)

    def _em_store(self, state, params) -> None:
        self.set_parameters(*params)

    def _initial_responsibilities(self, Zt: Tensor, mask: Tensor, lengths, generator, generators=None) -> Tensor:
        # Zt (*b, P, N, n), mask (*b, N, P) -> (*b, N, K); each member as its fit alone would
        data = Zt[..., 0, :, :]
        if self.init == "kmeans":  # the stacked local embeddings (as TPGMM's stacked projections), standardised
            E = self._manifold.embed(Zt).transpose(-3, -2)  # (*b, N, P, k)
            m = mask.unsqueeze(-1)
            mean = (E * m).sum(-3, keepdim=True) / m.sum(-3, keepdim=True).clamp_min(1)
            E = torch.where(m, E, mean).flatten(-2)  # unobserved entries: the frame's mean
            data = E / E.std(-2, keepdim=True).clamp_min(torch.finfo(E.dtype).eps)
        return initialisers.member_responsibilities(self.init, data, self.n_components, lengths=lengths,
                                                    generators=generators, random_state=generator)

    def extra_repr(self) -> str:
        """The structure, for ``repr``.

        Returns
        -------
        str
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_components={self.n_components}, n_frames={self.n_frames}, manifold={self._manifold!r}{b}"
