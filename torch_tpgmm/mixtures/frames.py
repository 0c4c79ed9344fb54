"""Task parameters as coordinate frames ``(A, b)`` (3.1, 4.1).

A frame maps local to global coordinates, ``x = A z + b``; projecting into it is
``z = A^{-1} (x - b)``, a solve (frames may be scaled or reflected, so never ``A^T``), or
the least-squares solution when ``A`` is not square. Leading dimensions of ``A`` and
``b`` are datapoints or time steps, so frames may move during a demonstration and during
reproduction; ``mask`` says which frames are observed where (4.1): values of ``A`` and
``b`` where the mask is False are never read and may be NaN.

Shapes: ``A (..., P, D, Dj)``, ``b (..., P, D)``, ``mask (..., P)`` bool.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from ..core.linalg import chunk_slices
from ..core.gaussian import as_index
from ..core.validation import as_tensor, check_int, check_tensor

__all__ = ["Frames", "rotation_2d", "block_diag_frames"]


def rotation_2d(angle: Tensor) -> Tensor:
    """Planar rotation matrices ``[[cos, -sin], [sin, cos]]`` (the ``R`` of (3.2.1)).

    Parameters
    ----------
    angle : Tensor (...) or float
        Angles in radians.

    Returns
    -------
    Tensor (..., 2, 2)
    """
    angle = torch.as_tensor(angle)
    c, s = angle.cos(), angle.sin()
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def block_diag_frames(blocks: Sequence[Tensor]) -> Tensor:
    """Batched block-diagonal matrix of square blocks.

    Parameters
    ----------
    blocks : sequence of Tensor (..., d_k, d_k)
        Leading dims broadcast together.

    Returns
    -------
    Tensor (..., sum d_k, sum d_k)
    """
    batch = torch.broadcast_shapes(*(blk.shape[:-2] for blk in blocks))
    blocks = [blk.expand(*batch, *blk.shape[-2:]) for blk in blocks]
    D = sum(blk.shape[-1] for blk in blocks)
    out = blocks[0].new_zeros(*batch, D, D)
    i = 0
    for blk in blocks:
        d = blk.shape[-1]
        out[..., i : i + d, i : i + d] = blk
        i += d
    return out


def _broadcast(shape_a, shape_b, name: str, other: str) -> torch.Size:
    """The common batch shape, or a ValueError naming the argument (not torch's RuntimeError)."""
    try:
        return torch.broadcast_shapes(shape_a, shape_b)
    except RuntimeError:
        raise ValueError(f"{name}: batch shape {tuple(shape_b)} does not broadcast with {other}'s "
                         f"{tuple(shape_a)}") from None


def _solve(A: Tensor, B: Tensor) -> Tensor:
    """``A^{-1} B`` by LU; a singular observed frame (possible with ``validate=False``) is a ValueError."""
    X, info = torch.linalg.solve_ex(A, B)
    if bool((info != 0).any()) or not bool(torch.isfinite(X).all()):
        raise ValueError("A: a frame is singular (Frames(..., validate=False) skipped the rank check)")
    return X


class Frames:
    """A set of P candidate frames, possibly moving and partially observed (3.1, 4.1).

    The leading dims ``...`` (``batch_shape``) index datapoints or time steps; ``()`` means one
    set of frames for everything. Values of ``A`` and ``b`` where the mask is False are never
    read (they may be NaN).

    Parameters
    ----------
    A : Tensor (..., P, D, Dj)
        Local -> global linear parts, ``x = A z + b``.
    b : Tensor (..., P, D)
        Origins; converted to A's dtype and device.
    mask : Tensor (..., P) of bool (or 0/1 integers), optional
        True where the frame is observed (default: all observed).
    validate : bool, default True
        Check finiteness and rank of the observed frames (``False`` skips it, for frames already
        checked).

    Raises
    ------
    ValueError
        Naming ``A``, ``b`` or ``mask``: wrong shapes, batch shapes that do not broadcast,
        non-finite or rank-deficient ``A`` or non-finite ``b`` where observed, or an entry
        (datapoint) with no observed frame.
    """

    def __init__(self, A: Tensor, b: Tensor, mask: Tensor | None = None, validate: bool = True):
        # NaN is allowed where a frame is unobserved: finiteness is checked by _validate
        A = check_tensor(A, "A", finite=False)
        b = check_tensor(b, "b", finite=False)
        if b.dtype != A.dtype or b.device != A.device:
            b = b.to(dtype=A.dtype, device=A.device)
        if A.dim() < 3:
            raise ValueError(f"A: expected shape (..., P, D, Dj), got {tuple(A.shape)}")
        P, D, Dj = A.shape[-3:]
        if 0 in (P, D, Dj):
            raise ValueError(f"A: expected shape (..., P, D, Dj) with P, D, Dj > 0, got {tuple(A.shape)}")
        if b.dim() < 2 or b.shape[-2:] != (P, D):
            raise ValueError(f"b: expected shape (..., {P}, {D}) to match A, got {tuple(b.shape)}")
        batch = _broadcast(A.shape[:-3], b.shape[:-2], "b", "A")
        if mask is None:
            mask = torch.ones(*batch, P, dtype=torch.bool, device=A.device)
        else:
            mask = as_tensor(mask, "mask").to(device=A.device)
            if mask.is_floating_point() or mask.is_complex():
                raise ValueError(f"mask: expected a bool (or 0/1 integer) tensor, got {mask.dtype}")
            if mask.dtype != torch.bool:
                if not bool(((mask == 0) | (mask == 1)).all()):
                    raise ValueError("mask: expected booleans (or 0/1)")
                mask = mask.bool()
            if mask.shape[-1:] != (P,):
                raise ValueError(f"mask: expected shape (..., {P}), got {tuple(mask.shape)}")
            batch = _broadcast(batch, mask.shape[:-1], "mask", "A and b")
        self.A = A.expand(*batch, P, D, Dj)
        self.b = b.expand(*batch, P, D)
        self.mask = mask.expand(*batch, P)
        if validate:
            self._validate()

    # ------------------------------------------------------------------ checks
    def _validate(self):
        m = self.mask
        if self.mask.numel() and not bool(m.any(-1).all()):
            raise ValueError("mask: some datapoints/time steps have no observed frame")
        # in chunks of the leading dims (bounded memory for long, moving frames)
        P, D, Dj = self.A.shape[-3:]
        A, b, m = self.A.reshape(-1, P, D, Dj), self.b.reshape(-1, P, D), m.reshape(-1, P)
        n_bad = 0
        for s in chunk_slices(A.shape[0], 4 * P * D * Dj * A.element_size()):
            ms = m[s]
            A_obs = torch.where(ms[..., None, None], A[s], torch.zeros((), dtype=A.dtype, device=A.device))
            b_obs = torch.where(ms[..., None], b[s], torch.zeros((), dtype=b.dtype, device=b.device))
            if not bool(torch.isfinite(A_obs).all()):
                raise ValueError("A: contains NaN or Inf where the frame is observed")
            if not bool(torch.isfinite(b_obs).all()):
                raise ValueError("b: contains NaN or Inf where the frame is observed")
            # rank check (cheap: frames are small)
            eye = torch.eye(D, Dj, dtype=A.dtype, device=A.device)
            sv = torch.linalg.svdvals(torch.where(ms[..., None, None], A[s], eye))
            tol = max(D, Dj) * torch.finfo(A.dtype).eps * sv[..., :1].clamp_min(1e-300)
            n_bad += int(((sv[..., -1:] <= tol).squeeze(-1) & ms).sum())
        if n_bad:
            raise ValueError(f"A: {n_bad} observed frame(s) are singular (rank-deficient)")

    # ------------------------------------------------------------------ shape info
    @property
    def n_frames(self) -> int:
        """P, the number of frames."""
        return self.A.shape[-3]

    @property
    def n_features(self) -> int:
        """D, the global dimension (the models' ``n_features``)."""
        return self.A.shape[-2]

    @property
    def local_features(self) -> int:
        """Dj, the local dimension (the models' ``local_features``)."""
        return self.A.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """The leading (datapoint / time) dims ``...``."""
        return self.A.shape[:-3]

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of ``A`` and ``b``."""
        return self.A.dtype

    @property
    def device(self) -> torch.device:
        """The device of ``A``, ``b`` and ``mask``."""
        return self.A.device

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("Frames without leading dimensions has no len()")
        return self.batch_shape[0]

    def __repr__(self) -> str:
        return (
            f"Frames(batch_shape={tuple(self.batch_shape)}, n_frames={self.n_frames}, "
            f"D={self.n_features}, Dj={self.local_features}, observed={int(self.mask.sum())}/{self.mask.numel()})"
        )

    # ------------------------------------------------------------------ algebra
    def safe_A(self) -> Tensor:
        """A with unobserved entries replaced by ``eye(D, Dj)`` (never NaN).

        Returns
        -------
        Tensor (..., P, D, Dj)
        """
        eye = torch.eye(self.n_features, self.local_features, dtype=self.dtype, device=self.device)
        return torch.where(self.mask[..., None, None], self.A, eye)

    def safe_b(self) -> Tensor:
        """b with unobserved entries replaced by zeros.

        Returns
        -------
        Tensor (..., P, D)
        """
        return torch.where(self.mask[..., None], self.b, torch.zeros((), dtype=self.dtype, device=self.device))

    def inverse(self) -> Tensor:
        """The projection matrices ``A^{-1}`` (or the pseudo-inverse ``A^+`` when ``Dj != D``).

        Computed by an LU solve (square) or a least-squares pseudo-inverse (rectangular), never by
        transposition.

        Returns
        -------
        Tensor (..., P, Dj, D)
            Identity-like where unobserved.

        Raises
        ------
        ValueError
            Naming ``A`` when an observed square frame is singular (possible with ``validate=False``).
        """
        A = self.safe_A()
        if self.n_features == self.local_features:
            eye = torch.eye(self.n_features, dtype=self.dtype, device=self.device).expand_as(A)
            return _solve(A, eye)
        return torch.linalg.pinv(A)

    def inverse_affine(self) -> tuple[Tensor, Tensor]:
        """``A^{-1}`` and ``A^{-1} b`` of the inverse map ``z = A^{-1} x - A^{-1} b``, from one solve.

        Square frames: one LU solve of ``A [M, c] = [I, b]`` (the homogeneous transform's inverse);
        rectangular: the pseudo-inverse.

        Returns
        -------
        A_inv : Tensor (..., P, Dj, D)
            Identity where unobserved.
        c : Tensor (..., P, Dj)
            Zero where unobserved.

        Raises
        ------
        ValueError
            Naming ``A`` when an observed square frame is singular.
        """
        A, b = self.safe_A(), self.safe_b()
        if self.n_features == self.local_features:
            eye = torch.eye(self.n_features, dtype=self.dtype, device=self.device).expand_as(A)
            sol = _solve(A, torch.cat([eye, b.unsqueeze(-1)], -1))
            return sol[..., :-1], sol[..., -1]
        A_inv = torch.linalg.pinv(A)
        return A_inv, (A_inv @ b.unsqueeze(-1)).squeeze(-1)

    def project(self, x: Tensor) -> Tensor:
        """Data seen from every frame, ``z_j = A_j^{-1} (x - b_j)`` (the projection of (3.4)): an LU
        solve for square frames, the pseudo-inverse for rectangular ones.

        Parameters
        ----------
        x : Tensor (..., D)
            Global points; converted to the frames' dtype and device.

        Returns
        -------
        Tensor (..., P, Dj)
            Zeros where a frame is not observed.

        Raises
        ------
        ValueError
            Naming ``x`` on a last dimension other than D or NaN/Inf; naming ``A`` when an observed
            square frame is singular (possible with ``validate=False``).
        """
        x = check_tensor(x, "x").to(dtype=self.dtype, device=self.device)
        if x.dim() < 1 or x.shape[-1] != self.n_features:
            raise ValueError(f"x: last dimension {x.shape[-1]} != frames' D={self.n_features}")
        diff = (x.unsqueeze(-2) - self.safe_b()).unsqueeze(-1)
        if self.n_features == self.local_features:          # an LU solve, not an explicit inverse
            z = _solve(self.safe_A(), diff).squeeze(-1)
        else:
            z = (self.inverse() @ diff).squeeze(-1)
        return torch.where(self.mask[..., None], z, torch.zeros((), dtype=self.dtype, device=self.device))

    def to_global(self, z: Tensor) -> Tensor:
        """Local points back to global coordinates, ``x_j = A_j z_j + b_j``.

        Parameters
        ----------
        z : Tensor (..., P, Dj)
            Local points.

        Returns
        -------
        Tensor (..., P, D)
        """
        return (self.safe_A() @ z.unsqueeze(-1)).squeeze(-1) + self.safe_b()

    def transform(self, C: Tensor, d: Tensor | None = None) -> "Frames":
        """Frames after the global affine map ``x' = C x + d``: ``A' = C A``, ``b' = C b + d``.

        Parameters
        ----------
        C : Tensor (..., D, D)
            Linear part.
        d : Tensor (..., D), optional
            Offset (none if None).

        Returns
        -------
        Frames
            Same mask.

        Raises
        ------
        ValueError
            Naming ``C`` or ``d`` on a bad shape or NaN/Inf.
        """
        D = self.n_features
        C = check_tensor(C, "C").to(dtype=self.dtype, device=self.device)
        if C.dim() < 2 or C.shape[-2:] != (D, D):
            raise ValueError(f"C: expected shape (..., {D}, {D}), got {tuple(C.shape)}")
        if d is not None:
            d = check_tensor(d, "d").to(dtype=self.dtype, device=self.device)
            if d.dim() < 1 or d.shape[-1] != D:
                raise ValueError(f"d: expected shape (..., {D}), got {tuple(d.shape)}")
        A = C @ self.safe_A()
        b = (C @ self.safe_b().unsqueeze(-1)).squeeze(-1)
        if d is not None:
            b = b + d
        return Frames(A, b, self.mask)

    # ------------------------------------------------------------------ manipulation
    def __getitem__(self, index) -> "Frames":
        """Index the leading (datapoint / time) dimensions."""
        if not self.batch_shape:
            raise IndexError("Frames without leading dimensions cannot be indexed")
        return Frames(self.A[index], self.b[index], self.mask[index], validate=False)

    def select(self, frame_indices: Sequence[int]) -> "Frames":
        """Keep only some frames (along P).

        Parameters
        ----------
        frame_indices : sequence of int
            Indices in ``range(P)`` (negative counted from the end).

        Returns
        -------
        Frames
            With ``len(frame_indices)`` frames.

        Raises
        ------
        ValueError
            Naming ``frame_indices`` when an index is out of range.
        """
        idx = torch.as_tensor(as_index(frame_indices, self.n_frames, "frame_indices"), dtype=torch.long,
                              device=self.device)
        return Frames(self.A.index_select(-3, idx), self.b.index_select(-2, idx), self.mask.index_select(-1, idx))

    def with_mask(self, mask: Tensor) -> "Frames":
        """Same frames with a further observability mask (``self.mask & mask``).

        Parameters
        ----------
        mask : Tensor (..., P) of bool
            Broadcast against the frames' ``(..., P)``.

        Returns
        -------
        Frames
        """
        mask = torch.as_tensor(mask, dtype=torch.bool, device=self.device)
        return Frames(self.A, self.b, self.mask & mask)

    def expand(self, *batch_shape: int) -> "Frames":
        """Broadcast to leading dims ``batch_shape`` (e.g. one row per datapoint), without copying.

        Parameters
        ----------
        *batch_shape : int
            The new leading dims.

        Returns
        -------
        Frames
        """
        P, D, Dj = self.A.shape[-3:]
        return Frames(
            self.A.expand(*batch_shape, P, D, Dj), self.b.expand(*batch_shape, P, D),
            self.mask.expand(*batch_shape, P), validate=False,
        )

    def repeat_interleave(self, lengths: Sequence[int]) -> "Frames":
        """Per-demonstration frames (M, P, ...) -> per-datapoint frames (sum(lengths), P, ...).

        Parameters
        ----------
        lengths : sequence of int
            M demonstration lengths.

        Returns
        -------
        Frames
            Batch shape ``(sum(lengths),)``.
        """
        rep = torch.as_tensor(list(lengths), device=self.device)
        return Frames(
            self.A.repeat_interleave(rep, 0), self.b.repeat_interleave(rep, 0),
            self.mask.repeat_interleave(rep, 0), validate=False,
        )

    @staticmethod
    def cat(frames: Sequence["Frames"], dim: int = 0) -> "Frames":
        """Concatenate along a leading dimension or along P.

        Parameters
        ----------
        frames : sequence of Frames
            Same P, D, Dj (along a leading dim) or the same batch shape (along P).
        dim : int or "frames", default 0
            A leading dimension ``>= 0``, or ``"frames"`` to concatenate along P.

        Returns
        -------
        Frames
        """
        if dim == "frames":
            return Frames(
                torch.cat([f.A for f in frames], -3), torch.cat([f.b for f in frames], -2),
                torch.cat([f.mask for f in frames], -1),
            )
        return Frames(
            torch.cat([f.A for f in frames], dim), torch.cat([f.b for f in frames], dim),
            torch.cat([f.mask for f in frames], dim), validate=False,
        )

    def to(self, dtype: torch.dtype | None = None, device=None) -> "Frames":
        """The frames with another dtype and/or device.

        Parameters
        ----------
        dtype : torch.dtype, optional
        device : torch.device or str, optional

        Returns
        -------
        Frames
        """
        return Frames(
            self.A.to(dtype=dtype, device=device), self.b.to(dtype=dtype, device=device),
            self.mask.to(device=device), validate=False,
        )

    def requires_grad_(self, flag: bool = True) -> "Frames":
        """Make ``A`` and ``b`` leaf tensors that require grad (for gradients w.r.t. frames).

        Parameters
        ----------
        flag : bool, default True

        Returns
        -------
        self
        """
        self.A = self.A.detach().clone().requires_grad_(flag)
        self.b = self.b.detach().clone().requires_grad_(flag)
        return self

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_poses(
        cls,
        position: Tensor,
        rotation: Tensor | None = None,
        n_leading: int = 1,
        trailing: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> "Frames":
        """Frames of the thesis's form from object poses.

        ``A = blockdiag(I_{n_leading}, R, I_r)``, ``b = (0, p, trailing)``: with ``n_leading = 1`` and
        no ``trailing`` this is (3.2.1)'s ``A = blockdiag(1, R), b = (0, p)`` (time passes through);
        with ``trailing`` the orientation angle ``alpha`` it is (4.2.1)'s ``A = blockdiag(1, R, 1)``,
        ``b = (0, p, alpha)``. The other hand as a frame (3.16)-(3.19) is the same form with the
        other hand's position and rotation.

        Parameters
        ----------
        position : Tensor (..., P, d)
            Object positions (NaN allowed where ``mask`` is False).
        rotation : Tensor (..., P, d, d) or (..., P), optional
            Rotation matrices, or angles when d = 2; identity if None.
        n_leading : int, default 1
            Pass-through dimensions before the position (time).
        trailing : Tensor (..., P, r) or (..., P), optional
            Offsets of pass-through dimensions after the position.
        mask : Tensor (..., P) of bool, optional
            Observed frames.

        Returns
        -------
        Frames
            ``A (..., P, n_leading + d + r, n_leading + d + r)``.

        Raises
        ------
        ValueError
            Naming ``position``, ``rotation``, ``n_leading`` or ``trailing`` on bad shapes or values.
        """
        # NaN may stand where a frame is unobserved (``mask``): finiteness is then Frames' check
        position = check_tensor(position, "position", finite=mask is None)
        if position.dim() < 1 or position.shape[-1] == 0:
            raise ValueError(f"position: expected shape (..., P, d) with d > 0, got {tuple(position.shape)}")
        n_leading = check_int(n_leading, "n_leading", minimum=0)
        d = position.shape[-1]
        kw = dict(dtype=position.dtype, device=position.device)
        if rotation is None:
            R = torch.eye(d, **kw).expand(*position.shape[:-1], d, d)
        else:
            R = check_tensor(rotation, "rotation", finite=mask is None).to(**kw)
            if R.shape == position.shape[:-1] and d == 2:
                R = rotation_2d(R)
            if R.shape[-2:] != (d, d):
                raise ValueError(f"rotation: expected (..., P, {d}, {d}) or angles (..., P) to match position "
                                 f"{tuple(position.shape)}, got {tuple(R.shape)}")
        try:
            batch = torch.broadcast_shapes(position.shape[:-1], R.shape[:-2])
        except RuntimeError as err:
            raise ValueError(f"rotation: leading dimensions {tuple(R.shape[:-2])} do not broadcast with position's "
                             f"{tuple(position.shape[:-1])}") from err
        blocks = [torch.eye(n_leading, **kw).expand(*batch, n_leading, n_leading)] if n_leading else []
        offsets = [torch.zeros(*batch, n_leading, **kw)] if n_leading else []
        blocks.append(R.expand(*batch, d, d))
        offsets.append(position.expand(*batch, d))
        if trailing is not None:
            trailing = check_tensor(trailing, "trailing").to(**kw)
            if trailing.dim() == len(batch):
                trailing = trailing.unsqueeze(-1)
            r = trailing.shape[-1]
            blocks.append(torch.eye(r, **kw).expand(*batch, r, r))
            offsets.append(trailing.expand(*batch, r))
        return cls(block_diag_frames(blocks), torch.cat(offsets, -1), mask)

    @classmethod
    def identity(cls, dim: int, n_frames: int = 1, batch_shape: Sequence[int] = (), dtype=None, device=None) -> "Frames":
        """P identity frames at the origin (e.g. the fixed robot frame).

        Parameters
        ----------
        dim : int
            D = Dj.
        n_frames : int, default 1
            P.
        batch_shape : sequence of int, default ()
            Leading dims.
        dtype : torch.dtype, optional
            Default: torch's default dtype.
        device : torch.device or str, optional

        Returns
        -------
        Frames
            ``A (*batch_shape, P, dim, dim)``, ``b`` zeros.

        Raises
        ------
        ValueError
            Naming ``dim``, ``n_frames`` or ``batch_shape`` when not valid integers.
        """
        dim, n_frames = check_int(dim, "dim"), check_int(n_frames, "n_frames")
        batch_shape = tuple(check_int(n, "batch_shape", minimum=0) for n in batch_shape)
        A = torch.eye(dim, dtype=dtype or torch.get_default_dtype(), device=device).expand(*batch_shape, n_frames, dim, dim)
        return cls(A, A.new_zeros(*batch_shape, n_frames, dim))
