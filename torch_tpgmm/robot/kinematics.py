"""Robot kinematics on pytorch-kinematics (3.2, 4.2): any URDF, batched FK, Jacobians, IK.

A :class:`Robot` wraps a ``pytorch_kinematics.Chain`` (:attr:`Robot.chain`) of a URDF and adds
only names, joint limits, end links and the base: :meth:`Robot.forward_kinematics` *is*
``chain.forward_kinematics`` (same values, bit for bit), :meth:`Robot.jacobian` is
``SerialChain.jacobian`` of one serial chain per end link, and :meth:`Robot.inverse_kinematics`
is batched damped least squares on that Jacobian. The thesis's robots are the project's own
URDFs in ``robots/`` (Barrett WAM 7-DOF with tool plate and tool link; COMAN upper body with
two 4-DOF arms, ``robots/README.md``), loaded by name; any other URDF is loaded by path.
The same files are loaded by PyBullet in :mod:`torch_tpgmm.sim`.

**Float64 build** (:func:`build_chain`). pytorch-kinematics' URDF loader turns every joint
origin into a float32 ``Transform3d`` (``rpy`` through a float32 quaternion), which leaves
about 2e-8 m of error even after ``.to(torch.float64)``. :func:`build_chain` lets
pytorch-kinematics parse the URDF and build its frame tree, then replaces every joint's
``offset`` by the homogeneous matrix ``Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` computed in
Python floats from the URDF's own numbers and stored as a float64 ``Transform3d``, every
joint ``axis`` by the float64 unit axis (URDF default ``(1, 0, 0)`` when absent), and every
link offset by ``None`` (URDF links carry no frame offset), and only then constructs
``pytorch_kinematics.Chain(root, dtype=torch.float64)`` so that all of the chain's
precomputed tensors come from the float64 numbers. It uses only ``build_chain_from_urdf``,
``Frame.joint.offset / axis``, ``Frame.link.offset``, ``Transform3d(matrix=...)`` and
``Chain(root, dtype=, device=)``, which exist in every pytorch-kinematics >= 0.7 (tested:
0.7.6, 0.8.0, 0.9.1, 0.10.0; what differs between them is detected by feature,
``urdf._pk_features``). WAM FK then equals an exact DH computation to ~1e-15 m. Other dtypes /
devices use a converted copy.

Shapes: ``q (..., n)`` with ``n = len(robot.joint_names)``. Poses are homogeneous
``(..., 4, 4)`` for a robot with one end effector (WAM) and ``(..., E, 4, 4)`` for several
(COMAN: ``E = 2``, order ``robot.end_links = ("RHand", "LHand")``). Jacobians are geometric,
rows ``[v; omega]`` in the base frame, reference point at the end-effector origin:
``(..., 6, n)`` or ``(..., E, 6, n)``.

Locating the URDFs (``robots_dir()``): (1) the environment variable ``TORCH_TPGMM_ROBOTS``,
(2) ``<package parent>/robots`` in a source checkout, (3) ``torch_tpgmm/robots`` shipped
as package data in a wheel.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import torch

from .ik import IKResult, _check_q, inverse_kinematics
from .urdf import ROBOTS, _Joint, _parse_urdf, _pk_chain_class, _pk_features, build_chain, robot_path

__all__ = ["Robot", "load_robot"]


class _JacobianBackwardFK(torch.autograd.Function):
    """End-link pose ``T (B, 4, 4)`` of a serial chain at ``th (B, n_l)`` whose backward is the
    chain's geometric Jacobian ``J = [Jv; Jw] (B, 6, n_l)`` (base frame, at the end-link origin):
    with ``dp/dq_j = Jv_j`` and ``dR/dq_j = [Jw_j]_x R``,

        dL/dq_j = Jv_j . G_p + Jw_j . m,   m = (M32 - M23, M13 - M31, M21 - M12),  M = G_R R^T,

    for the upstream gradient ``G = dL/dT`` (``G_p = G[:3, 3]``, ``G_R = G[:3, :3]``; the constant
    bottom row has no gradient). The forward is the chain's FK without a graph (the same values,
    bit for bit) keeping every frame's transform (pytorch-kinematics >= 0.9), from which the
    backward takes ``J, R``; when a graph of the backward is requested (``create_graph``) it
    recomputes them from ``th`` by plain autograd-traceable torch ops, so derivatives of every
    order stay correct (tests: gradcheck and gradgradcheck). Cost: one FK forward + the Jacobian
    products in the backward, instead of recording and replaying the FK kernel's graph."""

    @staticmethod
    def forward(ctx, th, robot, sc, link):
        ctx.robot, ctx.sc = robot, sc
        feat = _pk_features()
        if feat["jacobian_pose_is_fk"]:
            # pytorch-kinematics >= 0.9: every frame's transform, kept for the backward's Jacobian
            # (``jacobian_tensor(all_transforms=...)``: no second FK in a first-order backward)
            allT = sc.forward_kinematics_tensor(th.detach())
            ctx.save_for_backward(th, allT)
            return allT[sc.frame_to_idx[link]]
        ctx.save_for_backward(th)
        return robot._chain_fk(sc, th.detach(), False, [link])[link]

    @staticmethod
    def backward(ctx, G):
        th, *allT = ctx.saved_tensors
        sc = ctx.sc
        feat = _pk_features()
        if torch.is_grad_enabled() and feat["analytical_grad"]:
            # a recorded backward (create_graph) needs J as a function of th: pytorch-kinematics
            # >= 0.10 gives its FK tensor a first-order-only backward by default, so plain autograd
            J, T = sc.jacobian_tensor(th, ret_eef_pose=True,
                                      all_transforms=sc.forward_kinematics_tensor(th, analytical_grad=False))
        elif torch.is_grad_enabled() or not allT:
            J, T = sc.jacobian(th, ret_eef_pose=True)
        else:
            J, T = sc.jacobian_tensor(th, ret_eef_pose=True, all_transforms=allT[0])
        M = G[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2)
        m = torch.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
        g = (J[:, :3] * G[:, :3, 3, None]).sum(1) + (J[:, 3:] * m[:, :, None]).sum(1)
        return g, None, None, None


class Robot:
    """A kinematic tree from a URDF, with float64-exact batched FK, Jacobians and IK.

    The engine is a pytorch-kinematics chain built in float64 (:func:`build_chain`).

    Parameters
    ----------
    urdf_path : str or pathlib.Path
        The URDF file (the same one PyBullet loads).
    end_links : sequence of str
        Links whose poses :meth:`forward_kinematics` returns (one or more).
    joint_names : sequence of str or None, default None
        The actuated joints, in the order ``q`` uses; default every movable joint in URDF order.
        Movable joints left out are held at 0.
    name : str or None, default None
        A label (default the URDF's robot name).

    Raises
    ------
    ValueError
        If the file does not exist, a name is not a movable joint or a link of the URDF.
    """

    def __init__(self, urdf_path: str | Path, end_links: Sequence[str],
                 joint_names: Sequence[str] | None = None, name: str | None = None):
        self.urdf_path = Path(urdf_path).resolve()
        if not self.urdf_path.is_file():
            raise ValueError(f"urdf_path: {self.urdf_path} does not exist")
        self._urdf_text = self.urdf_path.read_text()
        rname, links, joints, root = _parse_urdf(self._urdf_text)
        self.name = name or rname
        self.base_link = root
        self.link_names: Tuple[str, ...] = tuple(links)
        movable = [j for j in joints if j.type != "fixed"]
        movable_names = [j.name for j in movable]
        if joint_names is None:
            joint_names = movable_names
        joint_names = list(joint_names)
        missing = [n for n in joint_names if n not in movable_names]
        if missing:
            raise ValueError(f"joint_names: {missing} are not movable joints of {self.urdf_path.name}; "
                             f"available: {movable_names}")
        if len(set(joint_names)) != len(joint_names):
            raise ValueError(f"joint_names: duplicates in {joint_names}")
        self.joint_names: Tuple[str, ...] = tuple(joint_names)
        if isinstance(end_links, str):
            end_links = (end_links,)
        end_links = tuple(end_links)
        if len(end_links) == 0:
            raise ValueError("end_links: at least one link is needed")
        bad = [l for l in end_links if l not in links]
        if bad:
            raise ValueError(f"end_links: {bad} are not links of {self.urdf_path.name}")
        self.end_links: Tuple[str, ...] = end_links
        self._joints = joints
        self._by_child = {j.child: j for j in joints}
        self._joint_by_name = {j.name: j for j in joints}
        # joints on the paths root -> end links, in topological order
        self._paths: Dict[str, List[_Joint]] = {}
        for l in links:
            path, cur = [], l
            while cur in self._by_child:
                j = self._by_child[cur]
                path.append(j)
                cur = j.parent
            self._paths[l] = path[::-1]
        lim = {j.name: (j.lower, j.upper) for j in movable}
        self._lower64 = [lim[n][0] for n in self.joint_names]
        self._upper64 = [lim[n][1] for n in self.joint_names]
        self._chain = None
        self._chains: Dict = {}
        self._serials: Dict = {}
        self._chain_index: List[int] | None = None
        self._frame_indices: Dict = {}
        self._limit_cache: Dict = {}
        #: backward of the end links' FK when q requires grad (``analytical_grad=False``):
        #: "jacobian" (default) the chain's geometric Jacobian (:class:`_JacobianBackwardFK`),
        #: "autograd" plain autograd through pytorch-kinematics' FK kernel. Same values and
        #: gradients (to rounding), both correct at every order; "jacobian" is ~2x faster.
        self.fk_backward = "jacobian"

    # ------------------------------------------------------------------------------ info
    @property
    def n_joints(self) -> int:
        """Number ``n`` of actuated joints (the length of ``q``)."""
        return len(self.joint_names)

    @property
    def n_end_effectors(self) -> int:
        """Number ``E`` of end links."""
        return len(self.end_links)

    def joint_limits(self, dtype=torch.float64, device=None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Joint limits from the URDF (``inf`` for continuous joints).

        Parameters
        ----------
        dtype : torch.dtype, default torch.float64
        device : torch.device or None, default None

        Returns
        -------
        lower : Tensor (n,)
        upper : Tensor (n,)
        """
        return (torch.tensor(self._lower64, dtype=dtype, device=device),
                torch.tensor(self._upper64, dtype=dtype, device=device))

    @property
    def lower(self) -> torch.Tensor:
        """Lower joint limits, Tensor (n,), float64."""
        return self.joint_limits()[0]

    @property
    def upper(self) -> torch.Tensor:
        """Upper joint limits, Tensor (n,), float64."""
        return self.joint_limits()[1]

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, joints={list(self.joint_names)}, end_links={list(self.end_links)}, "
                f"urdf={str(self.urdf_path)!r})")

    @property
    def chain(self):
        """The robot's ``pytorch_kinematics.Chain`` (float64, built by :func:`build_chain`);
        its joint order is ``chain.get_joint_parameter_names()``."""
        if self._chain is None:
            self._chain = build_chain(self._urdf_text)
            self._chains[(torch.float64, torch.device("cpu"))] = self._chain
            names = self._chain.get_joint_parameter_names()
            self._chain_index = [self.joint_names.index(n) if n in self.joint_names else -1 for n in names]
            self._identity_order = self._chain_index == list(range(len(names)))
        return self._chain

    def chain_joint_order(self) -> List[int]:
        """For each joint of :attr:`chain` (in its order), its index in ``joint_names``.

        Returns
        -------
        list of int
            ``-1`` for a joint held at 0.
        """
        self.chain
        return list(self._chain_index)

    def serial_chain(self, end_link: str | None = None):
        """The pytorch-kinematics ``SerialChain`` from the base to ``end_link`` (float64 build).

        Parameters
        ----------
        end_link : str or None, default None
            Default: the first end link.

        Returns
        -------
        pytorch_kinematics.SerialChain
        """
        return self._serial_for(end_link or self.end_links[0], torch.float64, "cpu")[0]

    # ------------------------------------------------------------------------------ limits
    def _limit_tensors(self, dtype, device):
        """Cached (lower, upper) for the checks (not to be modified; :meth:`joint_limits` copies)."""
        key = (dtype, device)
        lim = self._limit_cache.get(key)
        if lim is None:
            lim = self._limit_cache[key] = self.joint_limits(dtype, device)
        return lim

    def check_limits(self, q: torch.Tensor, tol: float = 1e-9) -> None:
        """Check that joint angles are within the joint limits.

        Parameters
        ----------
        q : Tensor (..., n)
            Joint angles.
        tol : float, default 1e-9
            Tolerance (rad) beyond the limits.

        Raises
        ------
        ValueError
            If an angle is outside the limits by more than ``tol`` (naming the joint).
        """
        self._raise_outside(_check_q(q, self.n_joints), tol)

    def _raise_outside(self, q: torch.Tensor, tol: float = 1e-9) -> None:
        lo, hi = self._limit_tensors(q.dtype, q.device)
        bad = (q < lo - tol) | (q > hi + tol)
        if bool(bad.any()):
            idx = torch.nonzero(bad)[0]
            j = int(idx[-1])
            val = float(q[tuple(idx.tolist())])
            raise ValueError(f"q: joint {self.joint_names[j]!r} = {val:.6g} outside its limits "
                             f"[{self._lower64[j]:.6g}, {self._upper64[j]:.6g}] "
                             f"({int(bad.sum())} value(s) out of range); use limits='clamp' or 'ignore'")

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp joint angles into the joint limits (gradient 0 outside, 1 inside).

        Parameters
        ----------
        q : Tensor (..., n)
            Joint angles.

        Returns
        -------
        Tensor (..., n)
        """
        q = _check_q(q, self.n_joints)
        lo, hi = self._limit_tensors(q.dtype, q.device)
        return torch.maximum(torch.minimum(q, hi), lo)

    def _checked(self, q, limits: str) -> torch.Tensor:
        """``_check_q`` + ``_limits`` in one pass for the hot FK / Jacobian calls: with
        ``limits="raise"`` a single fused test ``lo' <= q <= hi'`` (limits widened by the 1e-9
        tolerance; continuous joints bounded by the dtype's largest finite value, so NaN and
        Inf fail it too); only when it fails are the detailed checks run for their message."""
        if limits != "raise" or not isinstance(q, torch.Tensor) or not q.is_floating_point() \
                or q.ndim == 0 or q.shape[-1] != self.n_joints:
            return self._limits(_check_q(q, self.n_joints), limits)
        key = ("raise", q.dtype, q.device)
        lim = self._limit_cache.get(key)
        if lim is None:
            lo, hi = self._limit_tensors(q.dtype, q.device)
            big = torch.finfo(q.dtype).max
            lim = self._limit_cache[key] = ((lo - 1e-9).clamp(min=-big), (hi + 1e-9).clamp(max=big))
        if not bool(((q >= lim[0]) & (q <= lim[1])).all()):
            self._raise_outside(_check_q(q, self.n_joints))
            raise ValueError("q: outside the joint limits")   # pragma: no cover (float32 rounding of lo - 1e-9)
        return q

    def _limits(self, q, limits: str):
        if limits == "raise":
            self._raise_outside(q)
            return q
        if limits == "clamp":
            return self.clamp(q)
        if limits == "ignore":
            return q
        raise ValueError(f"limits: expected 'raise', 'clamp' or 'ignore', got {limits!r}")

    # ------------------------------------------------------------------------------ FK core
    def chain_for(self, dtype=torch.float64, device=None):
        """The pytorch-kinematics ``Chain`` in ``dtype`` on ``device``.

        The float64 build (:func:`build_chain`) itself for float64 on CPU, else a converted copy of
        it (cached).

        Parameters
        ----------
        dtype : torch.dtype, default torch.float64
        device : torch.device, str or None, default None
            Default CPU.

        Returns
        -------
        pytorch_kinematics.Chain
        """
        device = torch.device("cpu") if device is None else torch.device(device)
        key = (dtype, device)
        self.chain  # builds the float64 chain (key (float64, cpu)) on first use
        ch = self._chains.get(key)
        if ch is None:
            ch = copy.deepcopy(self.chain).to(dtype=dtype, device=device)
            self._chains[key] = ch
        return ch

    def _serial_for(self, link: str, dtype, device):
        """pytorch-kinematics ``SerialChain`` base -> ``link`` (dtype / device), and the index
        of each of its joints in ``joint_names`` (-1: held at 0)."""
        key = (link, dtype, torch.device(device))
        sc = self._serials.get(key)
        if sc is None:
            import pytorch_kinematics as pk
            sc = pk.SerialChain(self.chain_for(dtype, device), link, dtype=dtype, device=device)
            # SerialChain resets its root frame's joint to a default ``Joint()`` (float32 axis);
            # pytorch-kinematics < 0.10 then multiplies float32 by float64 in ``jacobian``. Casting
            # every frame to the chain's dtype touches only that default axis (the others already are)
            sc.to(dtype=dtype, device=device)
            idx = [self.joint_names.index(n) if n in self.joint_names else -1
                   for n in sc.get_joint_parameter_names()]
            sc = self._serials[key] = (sc, idx)
        return sc

    def _chain_q(self, q: torch.Tensor) -> torch.Tensor:
        """q (..., n) in ``joint_names`` order -> (B, n_chain) in the chain's joint order
        (joints not in ``joint_names`` held at 0)."""
        th = q.reshape(-1, self.n_joints)
        if self._identity_order:
            return th
        out = th.new_zeros((th.shape[0], len(self._chain_index)))
        cols = [i for i, k in enumerate(self._chain_index) if k >= 0]
        return out.index_copy(1, torch.tensor(cols, device=q.device),
                              th[:, [self._chain_index[i] for i in cols]])

    def _fk_frames(self, q: torch.Tensor, analytical_grad: bool = False,
                   names: Sequence[str] | None = None) -> Dict[str, torch.Tensor]:
        """{frame (= link) name: (B, 4, 4)} of ``names`` (default every frame) by the robot's
        ``Chain.forward_kinematics``."""
        return self._chain_fk(self.chain_for(q.dtype, q.device), self._chain_q(q), analytical_grad, names)

    def _serial_q(self, th: torch.Tensor, idx: List[int]) -> torch.Tensor:
        """th (B, n) in ``joint_names`` order -> (B, n_l) for a serial chain's joints (``idx``)."""
        if idx == list(range(self.n_joints)):
            return th
        out = th.new_zeros((th.shape[0], len(idx)))
        keep = [i for i, k in enumerate(idx) if k >= 0]
        if keep:
            out[:, keep] = th[:, [idx[i] for i in keep]]
        return out

    def _chain_fk(self, ch, th: torch.Tensor, analytical_grad: bool, names: Sequence[str] | None):
        """``ch.forward_kinematics(th)`` restricted to ``names``: {name: (B, 4, 4)}."""
        feat = _pk_features()
        if feat["fk_tensor"]:
            # pytorch-kinematics >= 0.9: ``forward_kinematics`` is this kernel's output wrapped in
            # ``Transform3d(matrix=...)`` per frame; the tensor itself is taken here (the same
            # values; no wrappers). >= 0.10: with q requiring grad, ``analytical_grad=False`` is
            # plain autograd through the kernel (correct higher derivatives), True its first-order
            # analytical backward. 0.9 has plain autograd only.
            if feat["analytical_grad"]:
                allT = ch.forward_kinematics_tensor(th, analytical_grad=analytical_grad)
            else:
                allT = ch.forward_kinematics_tensor(th)
            names = names if names is not None else [ch.idx_to_frame[i] for i in range(allT.shape[0])]
            return {l: allT[ch.frame_to_idx[l]] for l in names}
        if names is None:
            return {k: v.get_matrix() for k, v in ch.forward_kinematics(th).items()}
        key = (id(ch), tuple(names))
        fidx = self._frame_indices.get(key)
        if fidx is None:
            fidx = self._frame_indices[key] = ch.get_frame_indices(*names)
        try:
            out = _pk_chain_class().forward_kinematics(ch, th, fidx)
        except TypeError:   # pytorch-kinematics without frame_indices: every frame
            out = ch.forward_kinematics(th)
        return {l: out[l].get_matrix() for l in names}

    # ------------------------------------------------------------------------------ public FK
    def forward_kinematics(self, q: torch.Tensor, links: Sequence[str] | None = None,
                           limits: str = "raise", analytical_grad: bool = False) -> torch.Tensor:
        """Poses of the end links (or of ``links``) in the base frame.

        Computed by the pytorch-kinematics chain (:attr:`chain`): equal bit for bit to
        ``chain.forward_kinematics(q)[link].get_matrix()`` for ``q (B, n)`` in the chain's order;
        dtype and device follow ``q``.

        Parameters
        ----------
        q : Tensor (..., n)
            Joint angles in ``joint_names`` order.
        links : str, sequence of str or None, default None
            Other links to return (default the end links).
        limits : {"raise", "clamp", "ignore"}, default "raise"
            "raise": ValueError if ``q`` leaves the URDF limits; "clamp": clamp ``q`` into them first
            (zero gradient outside); "ignore": evaluate as is.
        analytical_grad : bool, default False
            When ``q`` requires grad: False gives the end links' poses a backward by the chain's
            geometric Jacobian, correct at every order (``robot.fk_backward = "autograd"``, and any
            other ``links``, use plain autograd through pytorch-kinematics' FK kernel); True uses
            pytorch-kinematics' own analytical backward (>= 0.10; first order only). Same values.

        Returns
        -------
        Tensor (..., 4, 4) or (..., E, 4, 4)
            Homogeneous poses, one link or several.

        Raises
        ------
        ValueError
            If ``q`` has the wrong shape or dtype, is outside the limits (``limits="raise"``), or a
            link is unknown.
        """
        q = self._checked(q, limits)
        names = tuple(self.end_links if links is None else ([links] if isinstance(links, str) else links))
        bad = [l for l in names if l not in self.link_names]
        if bad:
            raise ValueError(f"links: unknown links {bad}")
        batch = q.shape[:-1]
        if names == self.end_links:
            # each end link by its SerialChain (the same products as Chain FK on its path: equal
            # bit for bit, tests check; only the path's frames are computed)
            th = q.reshape(-1, self.n_joints)
            jac_bw = (self.fk_backward == "jacobian" and not analytical_grad and th.requires_grad
                      and torch.is_grad_enabled())
            F = {}
            for l in names:
                sc, idx = self._serial_for(l, q.dtype, q.device)
                if jac_bw:
                    F[l] = _JacobianBackwardFK.apply(self._serial_q(th, idx), self, sc, l)
                else:
                    F[l] = self._chain_fk(sc, self._serial_q(th, idx), analytical_grad, [l])[l]
        else:
            F = self._fk_frames(q, analytical_grad, names)
        if len(names) == 1:
            return F[names[0]].reshape(batch + (4, 4))
        return torch.stack([F[l] for l in names], -3).reshape(batch + (len(names), 4, 4))

    def positions(self, q: torch.Tensor, limits: str = "raise") -> torch.Tensor:
        """End-link positions: the translation part of :meth:`forward_kinematics`.

        Parameters
        ----------
        q : Tensor (..., n)
            Joint angles.
        limits : {"raise", "clamp", "ignore"}, default "raise"
            "raise": ValueError if ``q`` leaves the URDF limits; "clamp": clamp ``q`` into them first
            (zero gradient outside); "ignore": evaluate as is.

        Returns
        -------
        Tensor (..., 3) or (..., E, 3)
        """
        return self.forward_kinematics(q, limits=limits)[..., :3, 3]

    def jacobian(self, q: torch.Tensor, limits: str = "raise", return_pose: bool = False):
        """Geometric Jacobian of the end links by pytorch-kinematics.

        ``SerialChain.jacobian`` of the float64 chain, one serial chain per end link: rows
        ``[v (3); omega (3)]`` in the base frame at the end-link origin; joints not on a link's path
        give zero columns.

        Parameters
        ----------
        q : Tensor (..., n)
            Joint angles.
        limits : {"raise", "clamp", "ignore"}, default "raise"
            "raise": ValueError if ``q`` leaves the URDF limits; "clamp": clamp ``q`` into them first
            (zero gradient outside); "ignore": evaluate as is.
        return_pose : bool, default False
            Also return the FK poses.

        Returns
        -------
        J : Tensor (..., 6, n) or (..., E, 6, n)
        poses : Tensor (..., 4, 4) or (..., E, 4, 4)
            Only with ``return_pose``.

        Raises
        ------
        ValueError
            If ``q`` has the wrong shape or is outside the limits (``limits="raise"``).
        """
        q = self._checked(q, limits)
        batch, n = q.shape[:-1], self.n_joints
        th = q.reshape(-1, n)
        Js, Ps = [], []
        for l in self.end_links:
            sc, idx = self._serial_for(l, q.dtype, q.device)
            cols = [k for k in idx if k >= 0]
            keep = [i for i, k in enumerate(idx) if k >= 0]
            Jl, Pl = sc.jacobian(self._serial_q(th, idx), ret_eef_pose=True)                       # (B, 6, n_l), (B, 4, 4)
            Ps.append(Pl)
            if cols == list(range(n)):      # the link's path has every joint, in order: no copy
                Js.append(Jl)
                continue
            J = th.new_zeros((th.shape[0], 6, n))
            if keep:
                J = J.index_copy(2, torch.tensor(cols, device=q.device), Jl[:, :, keep])
            Js.append(J)
        J = (Js[0] if len(Js) == 1 else torch.stack(Js, 1)).reshape(batch + Js[0].shape[1:] if len(Js) == 1
                                                                    else batch + (len(Js), 6, n))
        if return_pose:   # the serial chain's end pose: the same products as Chain FK (tests check equality)
            if not _pk_features()["jacobian_pose_is_fk"]:   # pytorch-kinematics 0.7 / 0.8: composed end to base
                return J, self.forward_kinematics(q, limits="ignore")
            P = Ps[0] if len(Ps) == 1 else torch.stack(Ps, 1)
            return J, P.reshape(batch + P.shape[1:])
        return J

    # ------------------------------------------------------------------------------ IK
    def inverse_kinematics(self, target: torch.Tensor, q0: torch.Tensor | None = None, damping: float = 0.05,
                           max_iter: int = 200, tol: float | None = None, rot_tol: float | None = None,
                           orientation_weight: float = 1.0, max_step: float = 0.3, n_restarts: int = 10,
                           random_state: int | torch.Generator | None = 0, on_failure: str = "raise") -> IKResult:
        """Batched damped-least-squares IK of the end links, joint limits enforced by clamping.

        ``dq = J^T (J J^T + damping^2 I)^{-1} e`` with ``e = [p* - p; w (R*, R)]``, the step norm
        capped at ``max_step`` (:func:`torch_tpgmm.robot.ik.inverse_kinematics`).

        Parameters
        ----------
        target : Tensor (..., 3), (..., E, 3), (..., 4, 4) or (..., E, 4, 4)
            Positions, or poses, of every end link.
        q0 : Tensor (..., n) or None, default None
            Start (default: mid-range of the limits, 0 where continuous).
        damping : float, default 0.05
            Damping of the least squares.
        max_iter : int, default 200
            Iterations per attempt.
        tol : float or None, default None
            Position tolerance (m); default 1e-6 in float64, 1e-4 in float32.
        rot_tol : float or None, default None
            Orientation tolerance (rad); default 1e-5 in float64, 1e-3 in float32.
        orientation_weight : float, default 1.0
            Weight of the orientation error against the position error.
        max_step : float, default 0.3
            Largest joint step per iteration (rad).
        n_restarts : int, default 10
            Restarts from random configurations within the limits for targets not reached.
        random_state : None, int or torch.Generator, default 0
            The restarts' randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
            same numbers at every call, a generator advances, None is torch's global generator).
        on_failure : {"raise", "return"}, default "raise"
            "raise": ValueError for a target out of reach or not reached; "return": the best
            limit-respecting ``q`` with ``converged`` False.

        Returns
        -------
        IKResult

        Raises
        ------
        ValueError
            With ``on_failure="raise"``, if a target is out of reach (beyond :meth:`max_reach`) or
            did not converge; on bad arguments.
        """
        return inverse_kinematics(self, target, q0, damping=damping, max_iter=max_iter, tol=tol, rot_tol=rot_tol,
                                  orientation_weight=orientation_weight, max_step=max_step, n_restarts=n_restarts,
                                  random_state=random_state, on_failure=on_failure)

    def path_joint_names(self, link: str | None = None) -> Tuple[str, ...]:
        """The joints on the path from the base to ``link`` (fixed ones included), base first.

        Parameters
        ----------
        link : str or None, default None
            Default: the first end link.

        Returns
        -------
        tuple of str
        """
        return tuple(j.name for j in self._paths[link or self.end_links[0]])

    def reach_origin(self, link: str | None = None, dtype=torch.float64, device=None) -> torch.Tensor:
        """The origin of the first movable joint on the path to ``link``, in the base frame.

        The centre of the ball of radius :meth:`max_reach` that ``link`` stays in.

        Parameters
        ----------
        link : str or None, default None
            Default: the first end link.
        dtype : torch.dtype, default torch.float64
        device : torch.device or None, default None

        Returns
        -------
        Tensor (3,)
        """
        path = self._paths[link or self.end_links[0]]
        first = next(j for j in path if j.type != "fixed")
        q = torch.zeros(self.n_joints, dtype=dtype, device=device)
        return self._fk_frames(q, names=[first.child])[first.child][0, :3, 3]   # its child frame, at q = 0

    def max_reach(self, link: str | None = None) -> float:
        """Upper bound of the distance from the first movable joint's origin to ``link``.

        The sum of the joint-to-joint offsets on its path.

        Parameters
        ----------
        link : str or None, default None
            Default: the first end link.

        Returns
        -------
        float
            In metres.
        """
        path = self._paths[link or self.end_links[0]]
        first = next((i for i, j in enumerate(path) if j.type != "fixed"), 0)
        return float(sum(math.sqrt(sum(v * v for v in j.xyz)) for j in path[first + 1:]))

def load_robot(name: str = "wam", end_links: Sequence[str] | None = None,
               joint_names: Sequence[str] | None = None) -> Robot:
    """Load a robot of the thesis, or any URDF.

    "wam": the Barrett WAM 7-DOF, end link ``wam_tool`` (``end_links=["wam_tool_plate"]`` for the
    tool plate); "coman": the COMAN's two 4-DOF arms, joints RShSag, RShLat, RShYaw, RElbj,
    LShSag, LShLat, LShYaw, LElbj, end links RHand, LHand.

    Parameters
    ----------
    name : str, default "wam"
        "wam", "coman", or the path of a ``.urdf`` file.
    end_links : sequence of str or None, default None
        End links (required for a URDF path).
    joint_names : sequence of str or None, default None
        The actuated joints, in the order ``q`` uses (default every movable joint).

    Returns
    -------
    Robot

    Raises
    ------
    ValueError
        If the name is unknown, or ``end_links`` is missing for a URDF path.
    """
    if not isinstance(name, (str, Path)):
        raise ValueError(f"name: expected one of {sorted(ROBOTS)} or a URDF path, got {type(name).__name__}")
    if name in ROBOTS:
        path = robot_path(name)
        links = tuple(end_links) if end_links is not None else ROBOTS[name][1]
        return Robot(path, links, joint_names=joint_names, name=name)
    p = Path(name)
    if p.suffix == ".urdf":
        if end_links is None:
            raise ValueError("end_links: required when loading a URDF file by path")
        return Robot(p, end_links, joint_names=joint_names)
    raise ValueError(f"name: unknown robot {name!r}; known: {sorted(ROBOTS)} or a .urdf path")
