"""Manifolds: ``Euclidean(d)``, ``Sphere3()`` (unit quaternions), ``Product(...)``; the one weighted
Fréchet (Karcher) mean.

A manifold's points are rows of *ambient* coordinates ``(..., n)`` (``n = ambient_dim``:
``d`` for ``R^d``, 4 for a unit quaternion); its tangent vectors are coordinates ``(..., d)``
(``d = dim``) in a fixed basis of each tangent space. Every manifold gives, batched over
leading dimensions and differentiable:

- ``exp(u, base)``: the exponential map ``Exp_base(u)`` (tangent -> manifold),
- ``log(x, base)``: the logarithmic map ``Log_base(x)`` (manifold -> tangent), its inverse,
- ``transport_matrix(base, target)``: the ``(d, d)`` matrix of the parallel transport along
  the geodesic from ``base`` to ``target`` (orthogonal: it preserves inner products),
- ``check_points(x, name)``: validation (``ValueError`` naming the argument).

Fréchet mean (Pennec 2006, "Intrinsic statistics on Riemannian manifolds", J. Math. Imaging Vis.;
Zeestraten et al. RA-L 2017, the maximum-likelihood mean of a Riemannian Gaussian):
the minimiser of ``sum_n w_n dist(m, x_n)^2`` is found by the Gauss-Newton iteration

    m <- Exp_m( sum_n w_n Log_m(x_n) / sum_n w_n ),

stopped when the update's tangent norm is at most ``tol`` for every member of the batch
(default ``64 eps`` of the dtype), or after ``max_iter`` iterations (then a
:class:`~torch_tpgmm.exceptions.ConvergenceWarning`). On ``R^d`` the first step is the
weighted average (closed form, no iteration).
"""
from __future__ import annotations

import warnings

import torch
from torch import Tensor

from ..core import gaussian as G
from ..exceptions import ConvergenceWarning
from ..core.validation import check_arguments, check_positive_int, check_tensor, validating
from . import quaternion as Q


def _require(x: Tensor, name: str, size: int) -> None:
    """``x`` (..., size): the manifold's coordinate size on the last dimension."""
    if x.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {tuple(x.shape)}")

__all__ = ["Manifold", "Euclidean", "Sphere3", "Product", "from_spec", "MEAN_MAX_ITER", "default_tol", "check_weights"]

#: iterations of the Karcher mean, the manifold product and the manifold conditioning at most
MEAN_MAX_ITER = 100


def default_tol(dtype: torch.dtype) -> float:
    """The default stopping threshold of the iterative estimates: ``64 eps`` of ``dtype``
    (1.4e-14 in float64, 7.6e-6 in float32), a few times the rounding of one update."""
    return 64 * torch.finfo(dtype).eps


def check_weights(weights, shape, like: Tensor, name: str = "weights") -> Tensor:
    """Non-negative finite weights broadcastable to ``shape`` (..., N), cast to ``like``."""
    w = check_tensor(weights, name).to(dtype=like.dtype, device=like.device)
    if w.dim() < 1:
        raise ValueError(f"{name}: expected one weight per point, shape (..., N) broadcasting with {tuple(shape)}, "
                         f"got a scalar")
    try:
        torch.broadcast_shapes(w.shape, tuple(shape))
    except RuntimeError:
        raise ValueError(f"{name}: shape {tuple(w.shape)} does not broadcast with the points' {tuple(shape)}") from None
    if bool((w < 0).any()):
        raise ValueError(f"{name}: must be >= 0")
    return w


class Manifold:
    """Base class of :class:`~torch_tpgmm.manifolds.Euclidean`, :class:`~torch_tpgmm.manifolds.Sphere3`
    and :class:`~torch_tpgmm.manifolds.Product` (the module docstring states the interface).

    Points have ``ambient_dim`` (``n``) coordinates, tangent vectors ``dim`` (``d``) coordinates.
    """

    ambient_dim: int
    dim: int

    # ------------------------------------------------------------------ the interface
    def exp(self, u: Tensor, base: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Exponential map ``Exp_base(u)``: tangent vectors at ``base`` to points.

        Parameters
        ----------
        u : Tensor (..., d)
            Tangent vectors at ``base``.
        base : Tensor (..., n)
            Base points (broadcast with ``u``).

        Returns
        -------
        Tensor (..., n)
            Points of the manifold.
        """
        raise NotImplementedError

    def log(self, x: Tensor, base: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Logarithmic map ``Log_base(x)``: points to tangent vectors at ``base``.

        Parameters
        ----------
        x : Tensor (..., n)
            Points.
        base : Tensor (..., n)
            Base points (broadcast with ``x``).

        Returns
        -------
        Tensor (..., d)
            Tangent vectors at ``base``.
        """
        raise NotImplementedError

    def transport_matrix(self, base: Tensor, target: Tensor) -> Tensor:  # pragma: no cover - abstract
        """The matrix of parallel transport from the tangent space at ``base`` to that at ``target``.

        Parameters
        ----------
        base : Tensor (..., n)
            Base points.
        target : Tensor (..., n)
            Target points.

        Returns
        -------
        Tensor (..., d, d)
        """
        raise NotImplementedError

    def check_points(self, x, name: str = "x", dtype=None, device=None) -> Tensor:  # pragma: no cover
        """Validated points of this manifold (unit quaternions renormalised to rounding).

        Parameters
        ----------
        x : Tensor or numpy.ndarray (..., n)
            Points.
        name : str, default "x"
            Argument name used in error messages.
        dtype : torch.dtype or None, default None
            Required dtype, when given.
        device : torch.device or None, default None
            Required device, when given.

        Returns
        -------
        Tensor (..., n)

        Raises
        ------
        ValueError
            If the shape, dtype or finiteness is wrong, or a point is off the manifold.
        """
        raise NotImplementedError

    def identity(self, dtype=None, device=None) -> Tensor:  # pragma: no cover - abstract
        """The identity point (origin of ``R^d``, the unit quaternion ``(1, 0, 0, 0)``).

        Parameters
        ----------
        dtype : torch.dtype or None, default None
        device : torch.device or None, default None

        Returns
        -------
        Tensor (n,)
        """
        raise NotImplementedError

    @property
    def spec(self) -> list:  # pragma: no cover - abstract
        """Plain data that rebuilds the manifold with :func:`~torch_tpgmm.manifolds.from_spec`."""
        raise NotImplementedError

    def embed(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        """An embedding in ``R^k`` whose Euclidean distances follow the geodesic ones (k-means initialisation).

        Parameters
        ----------
        x : Tensor (..., n)
            Points.

        Returns
        -------
        Tensor (..., k)
        """
        raise NotImplementedError

    @property
    def atoms(self) -> list:
        """``[(manifold, ambient_start, tangent_start)]`` of the factors (one for a single manifold)."""
        return [(self, 0, 0)]

    # ------------------------------------------------------------------ derived operations
    def transport(self, v: Tensor, base: Tensor, target: Tensor) -> Tensor:
        """Parallel transport of tangent vectors at ``base`` to ``target``.

        Parameters
        ----------
        v : Tensor (..., d)
            Tangent vectors at ``base``.
        base : Tensor (..., n)
            Base points.
        target : Tensor (..., n)
            Target points.

        Returns
        -------
        Tensor (..., d)
        """
        return (self.transport_matrix(base, target) @ v.unsqueeze(-1)).squeeze(-1)

    def distance(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance ``|Log_y(x)|``.

        Parameters
        ----------
        x : Tensor (..., n)
        y : Tensor (..., n)

        Returns
        -------
        Tensor (...)
        """
        return self.log(x, y).norm(dim=-1)

    def _initial_mean(self, x: Tensor, w: Tensor) -> Tensor:
        """Start of the Karcher iteration: the point of largest weight. x (..., N, n), w (..., N)."""
        idx = w.argmax(-1, keepdim=True)  # (..., 1)
        x = x.expand(*w.shape, x.shape[-1])
        return torch.gather(x, -2, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1])).squeeze(-2)

    def mean(self, x: Tensor, weights: Tensor | None = None, *, init: Tensor | None = None,
             max_iter: int = MEAN_MAX_ITER, tol: float | None = None) -> Tensor:
        """Weighted Fréchet (Karcher) mean (module docstring).

        Weights are normalised to sum to one; all-zero weights leave the start unchanged.

        Parameters
        ----------
        x : Tensor (..., N, n)
            Points.
        weights : Tensor (..., N) or None, default None
            Non-negative weights, broadcast with ``x``'s leading dimensions (default uniform).
        init : Tensor (..., n) or None, default None
            Start of the iteration (default the manifold's own, e.g. the chordal quaternion average
            on ``S^3``).
        max_iter : int, default 100
            Iterations at most.
        tol : float or None, default None
            Stop when the update's norm is below it (default ``64 eps`` of the dtype).

        Returns
        -------
        Tensor (..., n)

        Raises
        ------
        ValueError
            On points off the manifold, negative weights or bad shapes.
        """
        x = self.check_points(x, "x")
        if x.dim() < 2:
            raise ValueError(f"x: expected (..., N, {self.ambient_dim}), got {tuple(x.shape)}")
        max_iter = check_positive_int(max_iter, "max_iter")
        if weights is None:
            w = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
        else:
            w = check_weights(weights, x.shape[:-1], x)
        if init is not None:
            init = self.check_points(init, "init", dtype=x.dtype, device=x.device)
        return self._mean(x, w, init, max_iter, default_tol(x.dtype) if tol is None else float(tol))

    def _mean(self, x: Tensor, w: Tensor, init: Tensor | None, max_iter: int, tol: float,
              members: int = 0) -> Tensor:
        """:meth:`mean` on checked inputs (the EM's M-step calls it directly).

        The Karcher iteration ``u = sum_n w_n Log_m(x_n)``, ``m <- Exp_m(u)`` (Zeestraten et al.
        2017), stopped once ``max |u| <= tol``. With ``members > 0`` the leading ``members``
        dimensions are independent problems (the members of a batch of mixtures): each stops on
        its own (its ``m`` frozen once the maximum over its other dimensions is ``<= tol``), so it
        gets the iterate it would get alone.

        Parameters
        ----------
        x : Tensor (..., N, n)
            Points (checked).
        w : Tensor (..., N)
            Non-negative weights, broadcast with ``x``'s leading dimensions.
        init : Tensor (..., n) or None
            Start of the iteration (:meth:`_initial_mean` when None).
        max_iter : int
            Iterations at most.
        tol : float
            Stopping threshold on the update's tangent norm.
        members : int, default 0
            Leading dimensions of independent problems that stop separately.

        Returns
        -------
        Tensor (..., n)
        """
        batch = torch.broadcast_shapes(x.shape[:-2], w.shape[:-1])
        w = w.expand(*batch, w.shape[-1])
        w = w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)
        m = self._initial_mean(x, w) if init is None else init.expand(*batch, self.ambient_dim)
        if members:
            return self._mean_members(x, w, m, max_iter, tol, members)
        for _ in range(max_iter):
            u = (w.unsqueeze(-1) * self.log(x, m.unsqueeze(-2))).sum(-2)  # (..., d)
            m = self.exp(u, m)
            if float(u.detach().norm(dim=-1).max()) <= tol if u.numel() else True:
                return m
        self._warn_mean(tol, max_iter)
        return m

    def _mean_members(self, x: Tensor, w: Tensor, m: Tensor, max_iter: int, tol: float, members: int) -> Tensor:
        """The Karcher iteration of :meth:`_mean` from ``m (*b, ..., n)``, each of the leading
        ``members`` dimensions ``*b`` stopping on its own (frozen once converged)."""
        b = m.shape[:members]
        active = torch.ones(b, dtype=torch.bool, device=m.device)
        for _ in range(max_iter):
            u = (w.unsqueeze(-1) * self.log(x, m.unsqueeze(-2))).sum(-2)  # (*b, ..., d)
            step = u.detach().norm(dim=-1).reshape(*b, -1).amax(-1) if u.numel() else torch.zeros(b, device=m.device)
            m = torch.where(active.view(*b, *([1] * (m.dim() - members))), self.exp(u, m), m)
            active = active & (step > tol)
            if not bool(active.any()):
                return m
        self._warn_mean(tol, max_iter)
        return m

    def _warn_mean(self, tol: float, max_iter: int) -> None:
        warnings.warn(f"{type(self).__name__}.mean: the Karcher iteration did not reach tol={tol:g} in "
                      f"max_iter={max_iter} iterations (points spread near the cut locus?)", ConvergenceWarning,
                      stacklevel=4)

    def submanifold(self, dims) -> tuple["Manifold", list[int]]:
        """The manifold of the ambient coordinates ``dims`` and their tangent indices.

        Euclidean coordinates may be taken one by one and in any order, a quaternion's four
        coordinates only all together and in order (``w, x, y, z``); consecutive Euclidean
        coordinates form one :class:`~torch_tpgmm.manifolds.Euclidean`.

        Parameters
        ----------
        dims : sequence of int
            Ambient indices.

        Returns
        -------
        manifold : Manifold
        tangent_indices : list of int

        Raises
        ------
        ValueError
            Naming ``dims``, if they split a quaternion or are out of range.
        """
        idx = G.as_index(dims, self.ambient_dim, "dims")
        owner = {}
        for atom, a0, t0 in self.atoms:
            for k in range(atom.ambient_dim):
                owner[a0 + k] = (atom, a0, t0, k)
        pieces, tangent, i = [], [], 0
        while i < len(idx):
            atom, a0, t0, k = owner[idx[i]]
            if isinstance(atom, Euclidean):
                j = i
                while j < len(idx) and isinstance(owner[idx[j]][0], Euclidean):
                    at, b0, s0, kk = owner[idx[j]]
                    tangent.append(s0 + kk)
                    j += 1
                pieces.append(Euclidean(j - i))
                i = j
            else:
                want = [a0 + c for c in range(atom.ambient_dim)]
                if idx[i:i + atom.ambient_dim] != want:
                    raise ValueError(f"dims: the coordinates {want} of a {type(atom).__name__} factor must be "
                                     f"selected together and in order, got {idx}")
                pieces.append(Sphere3() if isinstance(atom, Sphere3) else atom)
                tangent.extend(range(t0, t0 + atom.dim))
                i += atom.ambient_dim
        return (pieces[0] if len(pieces) == 1 else Product(*pieces)), tangent

    def __eq__(self, other) -> bool:
        return isinstance(other, Manifold) and self.spec == other.spec

    def __hash__(self) -> int:
        return hash(repr(self.spec))


# ---------------------------------------------------------------------- the manifolds
class Euclidean(Manifold):
    """``R^d``: ``Exp_b(u) = b + u``, ``Log_b(x) = x - b``, the transport is the identity.

    The mean is the weighted average (no iteration). Every operation reduces to the Euclidean one
    exactly, so a :class:`~torch_tpgmm.manifolds.RiemannianGMM` on ``Euclidean(d)`` is the ordinary GMM.

    Parameters
    ----------
    d : int
        Dimension.

    Raises
    ------
    ValueError
        If ``d`` is not a positive int.
    """

    def __init__(self, d: int):
        self.ambient_dim = self.dim = check_positive_int(d, "d")

    def exp(self, u: Tensor, base: Tensor) -> Tensor:
        if validating():
            u, base = check_arguments(u=(u, "D"), base=(base, "D"))
            _require(u, "u", self.dim)
        return base + u

    def log(self, x: Tensor, base: Tensor) -> Tensor:
        if validating():
            x, base = check_arguments(x=(x, "D"), base=(base, "D"))
            _require(x, "x", self.dim)
        return x - base

    def transport(self, v: Tensor, base: Tensor, target: Tensor) -> Tensor:
        return v.expand(*torch.broadcast_shapes(v.shape[:-1], base.shape[:-1], target.shape[:-1]), self.dim)

    def transport_matrix(self, base: Tensor, target: Tensor) -> Tensor:
        batch = torch.broadcast_shapes(base.shape[:-1], target.shape[:-1])
        return torch.eye(self.dim, dtype=base.dtype, device=base.device).expand(*batch, self.dim, self.dim)

    def check_points(self, x, name: str = "x", dtype=None, device=None) -> Tensor:
        x = check_tensor(x, name, dtype, device)
        if x.dim() < 1 or x.shape[-1] != self.dim:
            raise ValueError(f"{name}: expected (..., {self.dim}) points of R^{self.dim}, got {tuple(x.shape)}")
        return x

    def identity(self, dtype=None, device=None) -> Tensor:
        return torch.zeros(self.dim, dtype=dtype, device=device)

    def embed(self, x: Tensor) -> Tensor:
        """The coordinates themselves.

        Parameters
        ----------
        x : Tensor (..., d)
            Points.

        Returns
        -------
        Tensor (..., d)
        """
        return x

    def _mean(self, x, w, init, max_iter, tol, members=0):
        w = w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)
        return (w.unsqueeze(-2) @ x).squeeze(-2)

    @property
    def spec(self) -> list:
        """``["euclidean", d]``."""
        return ["euclidean", self.dim]

    def __repr__(self) -> str:
        return f"Euclidean({self.dim})"


class Sphere3(Manifold):
    """Unit quaternions ``(w, x, y, z)`` (orientations; ``q`` and ``-q`` are the same one).

    Tangent vectors at ``g`` are body-frame coordinates in ``R^3`` (Zeestraten et al. RA-L
    2017, the quaternion manifold; riepybdlib ``quat_log`` / ``quat_exp``):

        Exp_g(u) = g exp_e(u),    Log_g(x) = log_e(g* x),

    with :func:`~torch_tpgmm.manifolds.quaternion.exp_identity` / ``log_identity``
    (``|u|`` = half the rotation angle). **Antipodes**: ``log_e`` uses the representative of
    ``g* x`` with non-negative scalar part (Zeestraten's ``arccos*``), so
    ``Log_g(x) = Log_g(-x) = Log_{-g}(x)``: log maps, means, responsibilities and densities
    are functions of orientations, not of quaternion signs, and ``|Log_g(x)| <= pi / 2``.

    **Parallel transport** along the geodesic ``g exp_e(t u)``, ``u = Log_g(h)``: in body
    coordinates the transported vector obeys ``dw/dt = -u x w`` (the Levi-Civita connection of
    the bi-invariant metric, ``nabla_X Y = [X, Y] / 2``, with ``[(0, a), (0, b)] = 2 (0, a x b)``),
    so it is the rotation by ``-|u|`` about ``u``:

        Gamma_{g -> h} = I - sin(m)/m [u]x + (1 - cos m)/m^2 [u]x^2,   m = |u|.

    This is the transport on the sphere embedded in R^4 (Absil, Mahony & Sepulchre 2008,
    "Optimization algorithms on matrix manifolds"; riepybdlib ``quat_parallel_transport``),
    ``v + (ub.v) ((cos m - 1) ub - sin m g)``, written in body coordinates (a test checks
    the two agree).
    It is orthogonal and maps ``Log_g(h)`` to ``-Log_h(g)``. The frame action ``x = q z`` (left
    product) leaves body coordinates unchanged: ``Log_{q mu}(q z) = Log_mu(z)``.

    The Karcher mean starts from the weighted average of the quaternions with their signs
    aligned to the chordal average of Markley et al. (2007, "Averaging quaternions", J. Guid.
    Control Dyn.: the eigenvector of the largest eigenvalue of ``sum_n w_n q_n q_n^T``,
    invariant to the signs of the ``q_n``), normalised. The start is a differentiable function
    of the data, so gradients through the unrolled iteration are those of the computed mean.
    """

    ambient_dim = 4
    dim = 3

    def exp(self, u: Tensor, base: Tensor) -> Tensor:
        if validating():
            u, base = check_arguments(u=(u, "T"), base=(base, "Q"))
            _require(u, "u", 3), _require(base, "base", 4)
        return Q.multiply(base, Q.exp_identity(u))

    def log(self, x: Tensor, base: Tensor) -> Tensor:
        if validating():
            x, base = check_arguments(x=(x, "Q"), base=(base, "Q"))
            _require(x, "x", 4)
        return Q.log_identity(Q.multiply(Q.conjugate(base), x))

    def transport_matrix(self, base: Tensor, target: Tensor) -> Tensor:
        u = self.log(target, base)
        m = Q._norm(u).unsqueeze(-1)  # (..., 1, 1)
        S = Q.skew(u)
        eye = torch.eye(3, dtype=u.dtype, device=u.device)
        return eye - Q._sinc(m) * S + 0.5 * Q._sinc(0.5 * m) ** 2 * (S @ S)

    def check_points(self, x, name: str = "x", dtype=None, device=None) -> Tensor:
        x = check_tensor(x, name, dtype, device)
        if x.dim() < 1 or x.shape[-1] != 4:
            raise ValueError(f"{name}: expected (..., 4) unit quaternions (w, x, y, z), got {tuple(x.shape)}")
        norm = x.norm(dim=-1, keepdim=True)
        tol = 1e-6 if x.dtype == torch.float64 else 1e-4
        if x.numel() and float((norm - 1).abs().max()) > tol:
            raise ValueError(f"{name}: quaternions must have unit norm (|norm - 1| <= {tol:g}), found "
                             f"{float((norm - 1).abs().max()):.3g}; normalise them first (Sphere3.project)")
        return x / norm

    @staticmethod
    def project(x: Tensor) -> Tensor:
        """The nearest unit quaternions ``x / |x|``.

        Parameters
        ----------
        x : Tensor (..., 4)
            Non-zero quaternions.

        Returns
        -------
        Tensor (..., 4)
        """
        return x / x.norm(dim=-1, keepdim=True)

    def identity(self, dtype=None, device=None) -> Tensor:
        return torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=device)

    def embed(self, x: Tensor) -> Tensor:
        """``vec(q q^T) / sqrt(2)``: sign-invariant, ``|e(p) - e(q)| = sin(theta)`` for the geodesic distance ``theta``.

        The chordal distance of rotation averaging (Hartley et al. 2013, IJCV), ``~ theta`` for nearby
        orientations.

        Parameters
        ----------
        x : Tensor (..., 4)
            Unit quaternions.

        Returns
        -------
        Tensor (..., 16)
        """
        return (x.unsqueeze(-1) * x.unsqueeze(-2)).flatten(-2) * 0.5 ** 0.5

    def _initial_mean(self, x: Tensor, w: Tensor) -> Tensor:
        with torch.no_grad():  # Markley's chordal average only picks the signs
            M = (x * w.unsqueeze(-1)).transpose(-1, -2) @ x  # (..., 4, 4) = sum_n w_n q_n q_n^T
            _, vecs = torch.linalg.eigh(G.symmetrize(M))
            sign = torch.where((x * vecs[..., -1].unsqueeze(-2)).sum(-1) < 0, -1.0, 1.0).to(x.dtype)
        # the sign-aligned weighted average, normalised: near Markley's (which it equals for
        # concentrated data to second order) and differentiable without an eigenvector's gradient
        m = ((w * sign).unsqueeze(-2) @ x).squeeze(-2)
        return m / m.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)

    @property
    def spec(self) -> list:
        """``["sphere3"]``."""
        return ["sphere3"]

    def __repr__(self) -> str:
        return "Sphere3()"


class Product(Manifold):
    """The Cartesian product of manifolds, e.g. ``Product(Euclidean(1), Euclidean(3), Sphere3())``.

    For (time, position, orientation): points ``(..., 1 + 3 + 4)``, tangent vectors
    ``(..., 1 + 3 + 3)``. Exp, Log and the transport act factor by factor (the transport matrix is
    block-diagonal); the Karcher mean is the tuple of the factors' means. Nested products are
    flattened.

    Parameters
    ----------
    *factors : Manifold
        The factors.

    Raises
    ------
    ValueError
        If a factor is not a Manifold, or there is none.
    """

    def __init__(self, *factors: Manifold):
        atoms = []
        for f in factors:
            if not isinstance(f, Manifold):
                raise ValueError(f"factors: expected Manifold instances, got {type(f).__name__}")
            atoms.extend(a for a, _, _ in f.atoms)
        if not atoms:
            raise ValueError("factors: a product needs at least one manifold")
        self.factors = atoms
        self._atoms, a0, t0 = [], 0, 0
        for a in atoms:
            self._atoms.append((a, a0, t0))
            a0, t0 = a0 + a.ambient_dim, t0 + a.dim
        self.ambient_dim, self.dim = a0, t0

    @property
    def atoms(self) -> list:
        """``[(manifold, ambient_start, tangent_start)]`` of the (flattened) factors."""
        return list(self._atoms)

    def _split(self, x: Tensor, tangent: bool) -> list[Tensor]:
        return [x[..., (t0 if tangent else a0):(t0 + a.dim if tangent else a0 + a.ambient_dim)]
                for a, a0, t0 in self._atoms]

    def exp(self, u: Tensor, base: Tensor) -> Tensor:
        return torch.cat([a.exp(ui, bi) for (a, _, _), ui, bi in
                          zip(self._atoms, self._split(u, True), self._split(base, False))], -1)

    def log(self, x: Tensor, base: Tensor) -> Tensor:
        return torch.cat([a.log(xi, bi) for (a, _, _), xi, bi in
                          zip(self._atoms, self._split(x, False), self._split(base, False))], -1)

    def transport(self, v: Tensor, base: Tensor, target: Tensor) -> Tensor:
        parts = [a.transport(vi, bi, ti) for (a, _, _), vi, bi, ti in
                 zip(self._atoms, self._split(v, True), self._split(base, False), self._split(target, False))]
        batch = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
        return torch.cat([p.expand(*batch, p.shape[-1]) for p in parts], -1)

    def transport_matrix(self, base: Tensor, target: Tensor) -> Tensor:
        blocks = [a.transport_matrix(bi, ti) for (a, _, _), bi, ti in
                  zip(self._atoms, self._split(base, False), self._split(target, False))]
        batch = torch.broadcast_shapes(*(b.shape[:-2] for b in blocks))
        rows = []
        for i, (a, _, t0) in enumerate(self._atoms):
            left = base.new_zeros(*batch, a.dim, t0)
            right = base.new_zeros(*batch, a.dim, self.dim - t0 - a.dim)
            rows.append(torch.cat([left, blocks[i].expand(*batch, a.dim, a.dim), right], -1))
        return torch.cat(rows, -2)

    def check_points(self, x, name: str = "x", dtype=None, device=None) -> Tensor:
        x = check_tensor(x, name, dtype, device)
        if x.dim() < 1 or x.shape[-1] != self.ambient_dim:
            raise ValueError(f"{name}: expected (..., {self.ambient_dim}) points of {self!r}, got {tuple(x.shape)}")
        return torch.cat([a.check_points(xi, name) for (a, _, _), xi in zip(self._atoms, self._split(x, False))], -1)

    def identity(self, dtype=None, device=None) -> Tensor:
        return torch.cat([a.identity(dtype, device) for a, _, _ in self._atoms])

    def embed(self, x: Tensor) -> Tensor:
        return torch.cat([a.embed(xi) for (a, _, _), xi in zip(self._atoms, self._split(x, False))], -1)

    def _mean(self, x, w, init, max_iter, tol, members=0):
        inits = self._split(init, False) if init is not None else [None] * len(self._atoms)
        parts = [a._mean(xi, w, ii, max_iter, tol, members) for (a, _, _), xi, ii in zip(self._atoms, self._split(x, False), inits)]
        batch = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
        return torch.cat([p.expand(*batch, p.shape[-1]) for p in parts], -1)

    @property
    def spec(self) -> list:
        """``["product", [factor specs]]``."""
        return ["product", [a.spec for a, _, _ in self._atoms]]

    def __repr__(self) -> str:
        return "Product(" + ", ".join(repr(a) for a, _, _ in self._atoms) + ")"


def from_spec(spec) -> Manifold:
    """The manifold of a :attr:`Manifold.spec` (plain data, e.g. saved with a model).

    Parameters
    ----------
    spec : list or Manifold
        A spec, or a manifold (returned as it is).

    Returns
    -------
    Manifold

    Raises
    ------
    ValueError
        If ``spec`` is not a manifold's spec.
    """
    if isinstance(spec, Manifold):
        return spec
    if isinstance(spec, (list, tuple)) and spec:
        kind = spec[0]
        if kind == "euclidean" and len(spec) == 2:
            return Euclidean(int(spec[1]))
        if kind == "sphere3" and len(spec) == 1:
            return Sphere3()
        if kind == "product" and len(spec) == 2:
            return Product(*(from_spec(s) for s in spec[1]))
    raise ValueError(f"manifold: expected a Manifold or its spec, got {spec!r}")
