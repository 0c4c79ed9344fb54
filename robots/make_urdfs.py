"""Generate ``wam.urdf`` and ``coman.urdf`` from the published numbers (see README.md).

Run ``python robots/make_urdfs.py`` to rewrite both files next to this script. The
numbers below are the only source of the URDFs; README.md names where each comes from.
The generated files are committed, so nothing needs to run at import time.
"""
from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent
PI = math.pi


def _f(x: float) -> str:
    """Shortest exact decimal form of a float (repr round-trips in float64)."""
    if x == 0.0:
        return "0"
    return repr(float(x))


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _rx(alpha: float, p):
    """Rotate p about x by alpha."""
    c, s = math.cos(alpha), math.sin(alpha)
    x, y, z = p
    # round away the 6e-17 of cos(pi/2); COM data have 8 decimals
    return (x, round(c * y - s * z, 12), round(s * y + c * z, 12))


def _cyl_between(p0, p1):
    """(xyz, rpy, length) of a cylinder (axis z) spanning p0 -> p1."""
    d = [b - a for a, b in zip(p0, p1)]
    length = math.sqrt(sum(c * c for c in d))
    mid = [(a + b) / 2 for a, b in zip(p0, p1)]
    if length < 1e-12:
        return mid, (0.0, 0.0, 0.0), 0.0
    ux, uy, uz = (c / length for c in d)
    # z axis -> u: pitch about y then yaw about z (rpy = (0, pitch, yaw))
    pitch = math.acos(max(-1.0, min(1.0, uz)))
    yaw = math.atan2(uy, ux)
    return mid, (0.0, pitch, yaw), length


def _shape_xml(kind: str, xyz, rpy, dims, rgba) -> str:
    if kind == "cylinder":
        geom = f'<cylinder radius="{_f(dims[0])}" length="{_f(dims[1])}"/>'
    elif kind == "sphere":
        geom = f'<sphere radius="{_f(dims[0])}"/>'
    else:
        geom = f'<box size="{_v(*dims)}"/>'
    org = f'<origin xyz="{_v(*xyz)}" rpy="{_v(*rpy)}"/>'
    return (f"    <visual>{org}<geometry>{geom}</geometry>"
            f'<material name="c{rgba[0]}{rgba[1]}{rgba[2]}"><color rgba="{_v(*rgba)}"/></material></visual>\n'
            f"    <collision>{org}<geometry>{geom}</geometry></collision>\n")


def _visual_xml(kind: str, xyz, rpy, dims, rgba) -> str:
    """A visual-only shape (no collision element: drawn, never touched, no effect on the dynamics)."""
    return _shape_xml(kind, xyz, rpy, dims, rgba).split("\n")[0] + "\n"


def _link_xml(name, mass, com, inertia, inertia_rpy=(0.0, 0.0, 0.0), shapes=()) -> str:
    ixx, ixy, ixz, iyy, iyz, izz = inertia
    out = [f'  <link name="{name}">\n',
           f'    <inertial><origin xyz="{_v(*com)}" rpy="{_v(*inertia_rpy)}"/><mass value="{_f(mass)}"/>'
           f'<inertia ixx="{_f(ixx)}" ixy="{_f(ixy)}" ixz="{_f(ixz)}" iyy="{_f(iyy)}" iyz="{_f(iyz)}" izz="{_f(izz)}"/>'
           f"</inertial>\n"]
    out += list(shapes)
    out.append("  </link>\n")
    return "".join(out)


def _joint_xml(name, jtype, parent, child, xyz, rpy=(0.0, 0.0, 0.0), axis=None, limits=None,
               effort=100.0, velocity=5.0) -> str:
    s = (f'  <joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
         f'<origin xyz="{_v(*xyz)}" rpy="{_v(*rpy)}"/>')
    if axis is not None:
        s += f'<axis xyz="{_v(*axis)}"/>'
    if limits is not None:
        s += (f'<limit lower="{_f(limits[0])}" upper="{_f(limits[1])}" effort="{_f(effort)}" '
              f'velocity="{_f(velocity)}"/><dynamics damping="0" friction="0"/>')
    return s + "</joint>\n"


def _cyl_inertia(m, r, h):
    """Solid cylinder along z: (ixx, ixy, ixz, iyy, iyz, izz)."""
    ixx = m * (3 * r * r + h * h) / 12.0
    return (ixx, 0.0, 0.0, ixx, 0.0, m * r * r / 2.0)


def _box_inertia(m, sx, sy, sz):
    return (m * (sy * sy + sz * sz) / 12.0, 0.0, 0.0, m * (sx * sx + sz * sz) / 12.0, 0.0,
            m * (sx * sx + sy * sy) / 12.0)


# A massless-looking link still needs an explicit inertial (robots.md pitfalls):
TINY_MASS = 1e-4
TINY_INERTIA = (1e-8, 0.0, 0.0, 1e-8, 0.0, 1e-8)

# ---------------------------------------------------------------------------------------
# Barrett WAM 7-DOF: standard DH rows (a, alpha, d), limits, mass, COM (DH frame i),
# inertia about COM in DH-frame-i axes (ixx, ixy, ixz, iyy, iyz, izz).
# Sources: Barrett WAM manual D1001 AH.00 Tables 5-6; libbarrett config/wam7w.conf.
# ---------------------------------------------------------------------------------------
WAM_DH = [  # a, alpha, d
    (0.0, -PI / 2, 0.0),
    (0.0, PI / 2, 0.0),
    (0.045, -PI / 2, 0.55),
    (-0.045, PI / 2, 0.0),
    (0.0, -PI / 2, 0.30),
    (0.0, PI / 2, 0.0),
    (0.0, -PI / 2, 0.0609),
]
WAM_LIMITS = [(-2.6, 2.6), (-2.0, 2.0), (-2.8, 2.8), (-0.9, 3.1), (-4.76, 1.24), (-1.6, 1.6),
              (-3.0, 3.0)]
WAM_MASS = [10.7677, 3.8749, 1.8023, 2.17266212, 0.35655692, 0.40915886, 0.07548270]
WAM_COM = [
    (-0.00443, 0.12189, -0.00066),
    (-0.00237, 0.03106, 0.01542),
    (-0.03826, 0.20751, 0.00003),
    (0.00553408, 0.00006822, 0.11927695),
    (0.00005483, 0.02886286, 0.00148493),
    (-0.00005923, -0.01686123, 0.02419052),
    (0.00014836, 0.00007252, -0.00335185),
]
WAM_INERTIA = [
    (0.13488033, -0.00213041, -0.00012485, 0.11328369, 0.00068555, 0.09046330),
    (0.02140958, 0.00027172, 0.00002461, 0.01377875, -0.00181920, 0.01558906),
    (0.05911077, -0.00249612, 0.00000738, 0.00324550, -0.00001767, 0.05927043),
    (0.01067491, 0.00004503, -0.00135557, 0.01058659, -0.00011002, 0.00282036),
    (0.00037112, -0.00000008, -0.00000003, 0.00019434, -0.00001613, 0.00038209),
    (0.00054889, 0.00000019, -0.00000010, 0.00023846, -0.00004430, 0.00045133),
    (0.00003911, 0.00000019, 0.0, 0.00003877, 0.0, 0.00007614),
]
WAM_BASE_HEIGHT = 0.346   # J1 frame above the base link
WAM_BASE_MASS = 9.97
WAM_TOOL_PLATE_ALPHA = PI / 2   # libbarrett's extra twist after link 7 (a = d = 0)
# Project choices (not from Barrett): a tool (rolling-pin / broom handle) link whose frame
# is the tool point 0.10 m beyond the tool plate along its z axis, 0.2 kg handle.
WAM_TOOL_LENGTH = 0.10
WAM_TOOL_MASS = 0.2
WAM_TOOL_RADIUS = 0.015


def wam_urdf() -> str:
    out = ['<?xml version="1.0"?>\n',
           "<!-- Barrett WAM 7-DOF, generated by robots/make_urdfs.py; sources in robots/README.md -->\n",
           '<robot name="wam">\n']
    grey, dark = (0.75, 0.75, 0.78, 1.0), (0.25, 0.25, 0.28, 1.0)
    # base: mass from robots.md; COM/inertia approximated as a 0.2 x 0.2 x 0.346 box (fixed base)
    base_shapes = [_shape_xml("box", (0, 0, WAM_BASE_HEIGHT / 2), (0, 0, 0), (0.2, 0.2, WAM_BASE_HEIGHT), dark)]
    out.append(_link_xml("wam_base", WAM_BASE_MASS, (0.0, 0.0, WAM_BASE_HEIGHT / 2),
                         _box_inertia(WAM_BASE_MASS, 0.2, 0.2, WAM_BASE_HEIGHT), shapes=base_shapes))
    parent = "wam_base"
    for i in range(7):
        link = f"wam_link{i + 1}"
        if i == 0:
            xyz, rpy = (0.0, 0.0, WAM_BASE_HEIGHT), (0.0, 0.0, 0.0)
        else:
            a, alpha, d = WAM_DH[i - 1]
            xyz, rpy = (a, 0.0, d), (alpha, 0.0, 0.0)
        out.append(_joint_xml(f"wam_j{i + 1}", "revolute", parent, link, xyz, rpy, axis=(0, 0, 1),
                              limits=WAM_LIMITS[i]))
        a, alpha, d = WAM_DH[i]
        # inertial origin of link i = (a_i, 0, d_i) + Rx(alpha_i) com_i, rpy (alpha_i, 0, 0)
        c = _rx(alpha, WAM_COM[i])
        com = (round(a + c[0], 12), c[1], round(d + c[2], 12))
        # visual: a sphere at the joint and a cylinder to the next joint origin (a_i, 0, d_i)
        shapes = [_shape_xml("sphere", (0, 0, 0), (0, 0, 0), (0.06 if i < 4 else 0.04,), grey)]
        mid, crpy, length = _cyl_between((0.0, 0.0, 0.0), (a, 0.0, d))
        if length > 0.02:
            shapes.append(_shape_xml("cylinder", mid, crpy, (0.04 if i < 4 else 0.03, length), grey))
        out.append(_link_xml(link, WAM_MASS[i], com, WAM_INERTIA[i], (alpha, 0.0, 0.0), shapes))
        parent = link
    # fixed tool joint: last DH row (d7 along z, alpha7) composed with libbarrett's +pi/2
    a7, alpha7, d7 = WAM_DH[6]
    out.append(_joint_xml("wam_tool_plate_joint", "fixed", "wam_link7", "wam_tool_plate",
                          (a7, 0.0, d7), (alpha7 + WAM_TOOL_PLATE_ALPHA, 0.0, 0.0)))
    out.append(_link_xml("wam_tool_plate", TINY_MASS, (0, 0, 0), TINY_INERTIA,
                         shapes=[_shape_xml("cylinder", (0, 0, -0.005), (0, 0, 0), (0.045, 0.01), dark)]))
    out.append(_joint_xml("wam_tool_joint", "fixed", "wam_tool_plate", "wam_tool", (0.0, 0.0, WAM_TOOL_LENGTH)))
    out.append(_link_xml("wam_tool", WAM_TOOL_MASS, (0.0, 0.0, -WAM_TOOL_LENGTH / 2),
                         _cyl_inertia(WAM_TOOL_MASS, WAM_TOOL_RADIUS, WAM_TOOL_LENGTH),
                         shapes=[_shape_xml("cylinder", (0, 0, -WAM_TOOL_LENGTH / 2), (0, 0, 0),
                                            (WAM_TOOL_RADIUS, WAM_TOOL_LENGTH), (0.6, 0.4, 0.2, 1.0))]))
    out.append("</robot>\n")
    return "".join(out)


# ---------------------------------------------------------------------------------------
# COMAN upper body: torso + two 4-DOF arms (right arm numbers; left mirrors y).
# Source: IIT ADVRHumanoids/iit-coman-ros-pkg, coman_urdf/urdf/parts/{arms,no_forearms,torso}.urdf.xacro
# ---------------------------------------------------------------------------------------
COMAN_RIGHT = [  # joint, child link, origin, axis, limits (right), child mass, child COM
    ("RShSag", "RShp", (-0.01498, -0.0825, 0.15771), (0, 1, 0), (-3.4034, 1.6581), 0.568, (0.00995, -0.0387, 0.0002)),
    ("RShLat", "RShr", (0.0, -0.0733, 0.0), (1, 0, 0), (-2.094, 0.314), 0.777, (-0.0039, 0.0, -0.0049)),
    ("RShYaw", "RAtr", (0.0, 0.0, -0.04481), (0, 0, 1), (-1.5708, 1.5708), 1.046, (0.0023, -0.0071, -0.0575)),
    ("RElbj", "RElb", (0.015, 0.0, -0.13519), (0, 1, 0), (-2.3562, 0.0), 0.633, (-0.0007, -0.0009, -0.0009)),
]
COMAN_TORSO_MASS = 6.36
COMAN_TORSO_COM = (-0.0359, 0.0, 0.1176)
COMAN_FOREARM_PLATE = (-0.015, 0.0, -0.05)   # in the elbow frame
COMAN_FOREARM_MASS = 0.263
COMAN_FOREARM_COM_DROP = 0.085               # COM below the plate
COMAN_HAND = (-0.015, 0.0, -0.22)            # tool point in the elbow frame (4-DOF variant)
# Project approximations (IIT's inertia tensors are not reproduced here): each link's
# inertia is that of a solid cylinder (axis z) of the link's mass with the radius / length
# below; the torso is a box of 0.16 x 0.30 x 0.35 m.
COMAN_CYL = {"ShSag": (0.04, 0.08), "ShLat": (0.04, 0.06), "ShYaw": (0.035, 0.135), "Elbj": (0.035, 0.06),
             "Forearm": (0.03, 0.17)}
COMAN_TORSO_BOX = (0.16, 0.30, 0.35)
# The lower body, drawn only (visual shapes of the fixed torso link: the model's base is fixed,
# there are no leg joints, nothing here enters the dynamics or the kinematics). Lengths from the
# same IIT files, legs.urdf.xacro / torso.urdf.xacro: the upper torso (our "torso" frame,
# IIT's DWYTorso) sits (0.020281504, 0, 0.11912053 + 0.04749999) above the Waist frame
# (WaistLat + WaistYaw origins); the Waist frame is 0.52 m above the soles (the meshes'
# base_link_z_translation); hips at (0, +-(0.023 + 0.0496), 0) from the Waist, thigh 0.1024 + 0.1234 m
# (HipYaw, KneeSag), shank 0.201 m (AnkLat), ankle 0.0932 m above the sole (the foot meshes' origin).
COMAN_WAIST = (-0.020281504, 0.0, -(0.11912053 + 0.04749999))   # Waist frame in the torso frame
COMAN_WAIST_HEIGHT = 0.52
COMAN_HIP_Y = 0.023 + 0.0496
COMAN_THIGH = 0.1024 + 0.1234
COMAN_SHANK = 0.201
COMAN_ANKLE_HEIGHT = 0.0932
#: the sole plane of the standing robot (straight legs) in the torso frame: the floor of the
#: humanoid tasks (tasks/humanoid.py FLOOR_Z), -0.68662052 m
COMAN_SOLE_Z = COMAN_WAIST[2] - COMAN_WAIST_HEIGHT


def _torso_collision() -> str:
    """The torso's collision box (the box its inertia approximates; unchanged)."""
    org = f'<origin xyz="{_v(-0.0359, 0, 0.1176 - 0.02)}" rpy="0 0 0"/>'
    return f'    <collision>{org}<geometry><box size="{_v(*COMAN_TORSO_BOX)}"/></geometry></collision>\n'


def coman_body_visuals() -> list:
    """Visual-only shapes of the torso link that make the model look like COMAN (Fig. 3.9):
    chest, shoulder bar, neck, head with its camera, abdomen, pelvis, both legs (thigh, knee,
    shank, ankle, foot) standing straight with the soles at :data:`COMAN_SOLE_Z`. Boxes and
    cylinders at the joint positions of IIT's description (constants above); display only."""
    chest, dark, light, metal = (0.32, 0.33, 0.38, 1.0), (0.12, 0.12, 0.14, 1.0), (0.7, 0.7, 0.72, 1.0), \
        (0.55, 0.56, 0.6, 1.0)
    sh_y, sh_z = 0.0825, 0.15771                    # shoulder-pitch joints (COMAN_RIGHT[0] origin)
    v = [_visual_xml("box", (-0.03, 0, 0.085), (0, 0, 0), (0.13, 0.2, 0.15), chest),            # chest
         _visual_xml("cylinder", (-0.015, 0, sh_z), (PI / 2, 0, 0), (0.035, 2 * sh_y), metal),  # shoulder bar
         _visual_xml("box", (-0.025, 0, -0.03), (0, 0, 0), (0.1, 0.15, 0.09), dark),             # abdomen
         _visual_xml("cylinder", (-0.025, 0, 0.18), (0, 0, 0), (0.02, 0.04), metal),            # neck
         _visual_xml("box", (-0.025, 0, 0.235), (0, 0, 0), (0.1, 0.11, 0.09), light),            # head
         _visual_xml("box", (0.027, 0, 0.24), (0, 0, 0), (0.012, 0.09, 0.03), dark)]             # camera
    wx, _, wz = COMAN_WAIST
    v.append(_visual_xml("box", (wx - 0.01, 0, wz + 0.03), (0, 0, 0), (0.11, 0.19, 0.09), dark))  # pelvis
    for s in (-1.0, 1.0):
        y = s * COMAN_HIP_Y
        knee, ankle = wz - COMAN_THIGH, wz - COMAN_THIGH - COMAN_SHANK
        v += [_visual_xml("sphere", (wx, y, wz), (0, 0, 0), (0.04,), metal),                              # hip
              _visual_xml("cylinder", (wx, y, wz - COMAN_THIGH / 2), (0, 0, 0), (0.037, COMAN_THIGH), light),
              _visual_xml("sphere", (wx, y, knee), (0, 0, 0), (0.035,), metal),                           # knee
              _visual_xml("cylinder", (wx, y, knee - COMAN_SHANK / 2), (0, 0, 0), (0.032, COMAN_SHANK), light),
              _visual_xml("sphere", (wx, y, ankle), (0, 0, 0), (0.03,), metal),                           # ankle
              _visual_xml("box", (wx + 0.03, y, COMAN_SOLE_Z + 0.02), (0, 0, 0), (0.2, 0.09, 0.04), dark)]  # foot
    return v


def coman_urdf() -> str:
    out = ['<?xml version="1.0"?>\n',
           "<!-- COMAN upper body, two 4-DOF arms; generated by robots/make_urdfs.py; sources in robots/README.md -->\n",
           '<robot name="coman">\n']
    body, arm, hand = (0.3, 0.3, 0.35, 1.0), (0.8, 0.8, 0.8, 1.0), (0.9, 0.5, 0.2, 1.0)
    out.append(_link_xml("torso", COMAN_TORSO_MASS, COMAN_TORSO_COM,
                         _box_inertia(COMAN_TORSO_MASS, *COMAN_TORSO_BOX),
                         shapes=[_torso_collision()] + coman_body_visuals()))
    for side, sgn in (("R", 1.0), ("L", -1.0)):
        parent = "torso"
        for jname, child, org, axis, lim, mass, com in COMAN_RIGHT:
            jn, cn = side + jname[1:], side + child[1:]
            o = (org[0], sgn * org[1], org[2])
            c = (com[0], sgn * com[1], com[2])
            if side == "L" and jname == "RShLat":
                lim = (-lim[1], -lim[0])   # roll limits mirror
            r, h = COMAN_CYL[jname[1:]]
            shapes = [_shape_xml("sphere", (0, 0, 0), (0, 0, 0), (r,), arm)]
            if jname == "RShYaw":  # upper arm body down to the elbow
                shapes.append(_shape_xml("cylinder", (0.0075, 0, -0.135 / 2), (0, 0, 0), (r, 0.135), arm))
            if jname == "RShSag":  # the shoulder motor between pitch and roll (display only)
                shapes.append(_visual_xml("cylinder", (0, sgn * -0.0733 / 2, 0), (PI / 2, 0, 0),
                                          (0.03, 0.0733), (0.55, 0.56, 0.6, 1.0)))
            out.append(_joint_xml(jn, "revolute", parent, cn, o, axis=axis, limits=lim, effort=50.0))
            out.append(_link_xml(cn, mass, c, _cyl_inertia(mass, r, h), shapes=shapes))
            parent = cn
        r, h = COMAN_CYL["Forearm"]
        fa = side + "Forearm"
        out.append(_joint_xml(side + "ForearmJoint", "fixed", parent, fa, COMAN_FOREARM_PLATE))
        out.append(_link_xml(fa, COMAN_FOREARM_MASS, (0.0, 0.0, -COMAN_FOREARM_COM_DROP),
                             _cyl_inertia(COMAN_FOREARM_MASS, r, h),
                             shapes=[_shape_xml("cylinder", (0, 0, -COMAN_FOREARM_COM_DROP), (0, 0, 0), (r, h), arm)]))
        hn = side + "Hand"
        out.append(_joint_xml(side + "HandJoint", "fixed", parent, hn, COMAN_HAND))
        out.append(_link_xml(hn, TINY_MASS, (0, 0, 0), TINY_INERTIA,
                             shapes=[_shape_xml("sphere", (0, 0, 0), (0, 0, 0), (0.03,), hand)]))
    out.append("</robot>\n")
    return "".join(out)


def main() -> None:
    (HERE / "wam.urdf").write_text(wam_urdf())
    (HERE / "coman.urdf").write_text(coman_urdf())
    print("wrote", HERE / "wam.urdf", HERE / "coman.urdf")


if __name__ == "__main__":
    main()
