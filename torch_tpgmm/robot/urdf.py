"""URDF files of the robots and their float64 pytorch-kinematics chains.

:data:`ROBOTS`, :func:`robots_dir`, :func:`robot_path` locate the project's URDFs;
:func:`build_chain` builds a ``pytorch_kinematics.Chain`` whose joint origins and axes come
from the URDF's numbers in float64 (see "Float64 build" in :mod:`torch_tpgmm.robot.kinematics`);
``_parse_urdf`` reads joints, limits and the root link in Python floats (no float32 round trip).
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Dict, List, Tuple

import torch

__all__ = ["ROBOTS", "robots_dir", "robot_path", "build_chain"]

# name -> (file, default end-effector links)
ROBOTS: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "wam": ("wam.urdf", ("wam_tool",)),
    "coman": ("coman.urdf", ("RHand", "LHand")),
}


# ----------------------------------------------------------------------------------------
# locating files
# ----------------------------------------------------------------------------------------
def robots_dir() -> Path:
    """Folder holding the URDFs.

    ``$TORCH_TPGMM_ROBOTS``, else the checkout's ``robots/``, else the ``torch_tpgmm/robots``
    package data of an installed wheel.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        If ``$TORCH_TPGMM_ROBOTS`` is set but not a directory.
    FileNotFoundError
        If no folder with the URDFs is found.
    """
    env = os.environ.get("TORCH_TPGMM_ROBOTS")
    if env:
        p = Path(env).expanduser()
        if not p.is_dir():
            raise ValueError(f"TORCH_TPGMM_ROBOTS={env!r} is not a directory")
        return p
    checkout = Path(__file__).resolve().parents[2] / "robots"
    if (checkout / "wam.urdf").is_file():
        return checkout
    try:
        data = Path(str(resources.files("torch_tpgmm") / "robots"))
        if (data / "wam.urdf").is_file():
            return data
    except (ModuleNotFoundError, TypeError):  # pragma: no cover
        pass
    raise FileNotFoundError(
        "robot URDFs not found: set TORCH_TPGMM_ROBOTS, run from a source checkout with robots/, "
        "or install a wheel that ships torch_tpgmm/robots")


def robot_path(name: str) -> Path:
    """Path of the URDF of a named robot.

    Parameters
    ----------
    name : {"wam", "coman"}
        The robot.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        If the name is unknown.
    FileNotFoundError
        If the file is missing.
    """
    if name not in ROBOTS:
        raise ValueError(f"name: unknown robot {name!r}; known: {sorted(ROBOTS)}")
    p = robots_dir() / ROBOTS[name][0]
    if not p.is_file():
        raise FileNotFoundError(f"{p} does not exist")
    return p


# ----------------------------------------------------------------------------------------
# URDF parsing (float64 Python numbers, no float32 round trip)
# ----------------------------------------------------------------------------------------
@dataclass
class _Joint:
    name: str
    type: str          # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    xyz: Tuple[float, float, float]
    rpy: Tuple[float, float, float]
    axis: Tuple[float, float, float]
    lower: float
    upper: float


def _floats(s: str | None, default) -> Tuple[float, ...]:
    if s is None:
        return tuple(default)
    return tuple(float(v) for v in s.split())


def _parse_urdf(text: str):
    root = ET.fromstring(text)
    if root.tag != "robot":
        raise ValueError("urdf: root element is not <robot>")
    links = [l.get("name") for l in root.findall("link")]
    joints: List[_Joint] = []
    for j in root.findall("joint"):
        jt = j.get("type")
        if jt not in ("revolute", "continuous", "prismatic", "fixed"):
            raise ValueError(f"urdf: joint {j.get('name')!r} has unsupported type {jt!r}")
        org = j.find("origin")
        xyz = _floats(org.get("xyz") if org is not None else None, (0, 0, 0))
        rpy = _floats(org.get("rpy") if org is not None else None, (0, 0, 0))
        ax = j.find("axis")
        axis = _floats(ax.get("xyz") if ax is not None else None, (1, 0, 0))
        nrm = math.sqrt(sum(a * a for a in axis))
        if jt != "fixed" and nrm == 0:
            raise ValueError(f"urdf: joint {j.get('name')!r} has a zero axis")
        axis = tuple(a / nrm for a in axis) if nrm > 0 else axis
        lim = j.find("limit")
        if jt in ("revolute", "prismatic"):
            if lim is None:
                raise ValueError(f"urdf: joint {j.get('name')!r} has no <limit>")
            lower, upper = float(lim.get("lower", 0)), float(lim.get("upper", 0))
        else:
            lower, upper = -math.inf, math.inf
        joints.append(_Joint(j.get("name"), jt, j.find("parent").get("link"), j.find("child").get("link"),
                             xyz, rpy, axis, lower, upper))
    children = {j.child for j in joints}
    roots = [l for l in links if l not in children]
    if len(roots) != 1:
        raise ValueError(f"urdf: expected one root link, found {roots}")
    return root.get("name"), links, joints, roots[0]


def _origin_matrix(xyz, rpy) -> List[List[float]]:
    """URDF origin: T = Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll), as nested float64 lists."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    R = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
         [-sp, cp * sr, cp * cr]]
    return [R[0] + [xyz[0]], R[1] + [xyz[1]], R[2] + [xyz[2]], [0.0, 0.0, 0.0, 1.0]]


def _pk_chain_class():
    """``pytorch_kinematics.Chain`` (its ``forward_kinematics`` is called unbound on a
    ``SerialChain`` too, whose own override takes only serial inputs and one frame)."""
    import pytorch_kinematics as pk
    return pk.Chain


def _pk_features() -> Dict[str, bool]:
    """What the installed pytorch-kinematics offers (the project allows >= 0.7; tested 0.7.6,
    0.8.0, 0.9.1, 0.10.0):

    - ``fk_tensor``: ``Chain.forward_kinematics_tensor`` (>= 0.9), all frames as one tensor;
    - ``analytical_grad``: its ``analytical_grad`` switch (>= 0.10; before, FK has only plain autograd);
    - ``jacobian_pose_is_fk``: ``SerialChain.jacobian(..., ret_eef_pose=True)`` returns the FK
      products of ``forward_kinematics`` (>= 0.9, ``jacobian_tensor``); 0.7 / 0.8 compose the pose
      end to base inside ``calc_jacobian`` (equal to ~1e-16, not bit for bit).
    """
    global _PK_FEATURES
    if _PK_FEATURES is None:
        import inspect

        import pytorch_kinematics as pk
        fk_t = getattr(pk.Chain, "forward_kinematics_tensor", None)
        _PK_FEATURES = {
            "fk_tensor": fk_t is not None,
            "analytical_grad": fk_t is not None and "analytical_grad" in inspect.signature(fk_t).parameters,
            "jacobian_pose_is_fk": hasattr(pk.SerialChain, "jacobian_tensor"),
        }
    return _PK_FEATURES


_PK_FEATURES: Dict[str, bool] | None = None


def build_chain(urdf_text: str, dtype=torch.float64, device=None):
    """pytorch-kinematics ``Chain`` of a URDF with every joint origin and axis in float64.

    pytorch-kinematics parses the file; every joint origin and axis is then rebuilt from the
    URDF's numbers in float64 (module docstring, "Float64 build").

    Parameters
    ----------
    urdf_text : str
        The URDF XML.
    dtype : torch.dtype, default torch.float64
        Of the chain (the offsets are computed in Python floats, so float64 is exact).
    device : torch.device or None, default None

    Returns
    -------
    pytorch_kinematics.Chain

    Raises
    ------
    ValueError
        For a URDF this module cannot read.
    """
    import pytorch_kinematics as pk
    from pytorch_kinematics import transforms as tf

    _, _, joints, root_link = _parse_urdf(urdf_text)
    by_name = {j.name: j for j in joints}
    chain = pk.build_chain_from_urdf(urdf_text.encode() if isinstance(urdf_text, str) else urdf_text)
    root = chain.find_frame(root_link)  # pytorch-kinematics names each frame after its URDF link
    stack = [root]
    while stack:
        frame = stack.pop()
        stack.extend(frame.children)
        frame.link.offset = None
        j = by_name.get(frame.joint.name)
        if j is None:          # the root frame: no joint
            frame.joint.offset = None
            continue
        frame.joint.offset = tf.Transform3d(
            matrix=torch.tensor(_origin_matrix(j.xyz, j.rpy), dtype=torch.float64, device=device))
        frame.joint.axis = torch.tensor(j.axis, dtype=torch.float64, device=device)
    out = pk.Chain(root, dtype=torch.float64, device=device if device is not None else "cpu")
    return out if dtype == torch.float64 else out.to(dtype=dtype)
