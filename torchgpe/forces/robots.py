"""Kinematics-only robot descriptions built from published DH tables (URDF strings)."""

from __future__ import annotations

import math
import threading

__all__ = ["PANDA_DH", "PANDA_GRASPTARGET", "PANDA_GRIPPER", "dh_to_urdf", "panda_urdf",
           "serial_chain_from_urdf"]

#: Franka Emika Panda, modified (Craig) DH parameters: (a_{i-1}, d_i, alpha_{i-1}) for the
#: seven revolute joints, then the flange (fixed), as published by Franka Emika.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),  # flange
)


def dh_to_urdf(name: str, dh, num_revolute: int, tool=None) -> str:
    """URDF of a serial chain from modified DH rows ``(a, d, alpha)``.

    ``T_i = Rot_x(alpha) Trans_x(a) Rot_z(theta_i) Trans_z(d)`` equals a URDF joint with
    ``rpy = (alpha, 0, 0)`` and ``xyz = Rot_x(alpha) (a, 0, d)`` about its z axis. Rows past
    ``num_revolute`` become fixed joints. Links are named ``link0 .. linkN``. ``tool``,
    optional ``(xyz, rpy)`` of a tool frame in the last link, adds a fixed link ``tool``.
    """
    parts = [f'<robot name="{name}">', '  <link name="link0"/>']
    for k, (a, d, alpha) in enumerate(dh):
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        kind = "revolute" if k < num_revolute else "fixed"
        parts.append(f'  <link name="link{k + 1}"/>')
        parts.append(
            f'  <joint name="joint{k + 1}" type="{kind}">'
            f'<parent link="link{k}"/><child link="link{k + 1}"/>'
            f'<origin xyz="{xyz[0]!r} {xyz[1]!r} {xyz[2]!r}" rpy="{alpha!r} 0 0"/>'
            + ('<axis xyz="0 0 1"/><limit lower="-3.0" upper="3.0" effort="100" velocity="2"/>'
               if kind == "revolute" else "") + '</joint>')
    if tool is not None:
        xyz, rpy = tool
        parts.append('  <link name="tool"/>')
        parts.append(f'  <joint name="tool_joint" type="fixed"><parent link="link{len(dh)}"/>'
                     f'<child link="tool"/><origin xyz="{" ".join(repr(float(v)) for v in xyz)}"'
                     f' rpy="{" ".join(repr(float(v)) for v in rpy)}"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)


#: A parallel gripper's frame on the Panda's flange (link8), as ``(xyz, rpy)``: 0.1034 m
#: out (the Franka Hand's fingertip centre, its ``panda_hand_tcp``), the hand's -45 deg
#: about the flange axis, and turned over (rpy roll pi) so that its z axis points back
#: along the arm: a peg held along the gripper's -z sticks out of the hand, as in the
#: peg-in-hole datasets.
#:
#: It is not the common Panda URDF's ``panda_grasptarget`` (:data:`PANDA_GRASPTARGET`):
#: that frame lies 0.105 m past the flange and is not turned over, so the two differ by
#: 1.6 mm along the flange axis and by pi about x. Grasp offsets estimated in one frame
#: are biased by that much if read in the other; build the chain with the frame the rest
#: of the pipeline uses.
PANDA_GRIPPER = ((0.0, 0.0, 0.1034), (math.pi, 0.0, -math.pi / 4))

#: The common Panda URDF's ``panda_grasptarget`` frame in the flange (link8), as
#: ``(xyz, rpy)``: 0.105 m out, the hand's -45 deg about the flange axis.
PANDA_GRASPTARGET = ((0.0, 0.0, 0.105), (0.0, 0.0, -math.pi / 4))


def panda_urdf(tool=None) -> str:
    """Kinematics-only URDF of the Franka Panda (7 joints, links ``link0``..``link8``);
    ``tool`` (``(xyz, rpy)`` in the flange, e.g. :data:`PANDA_GRIPPER`) adds a link
    ``tool``."""
    return dh_to_urdf("panda", PANDA_DH, 7, tool)


def _rpy_matrix(rpy) -> list[list[float]]:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y),
                              math.sin(y))
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]


_PARSER_LOCK = threading.Lock()  # the parser's error hook is a module global


def _quietly(build, urdf):
    """``build(urdf)`` without the URDF parser's "Unknown tag" lines on stderr (tags such
    as ``<transmission>`` that pytorch-kinematics does not read, harmless for a chain)."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    with _PARSER_LOCK:
        saved = core.on_error
        core.on_error = lambda message: None
        try:
            return build(urdf)
        finally:
            core.on_error = saved


def _urdf_text(urdf) -> str:
    """The URDF text of ``urdf``: the text itself, or a path to a file holding it."""
    import os

    if isinstance(urdf, bytes):
        urdf = urdf.decode()
    if isinstance(urdf, os.PathLike) or (isinstance(urdf, str) and not urdf.lstrip()
                                         .startswith("<")):
        path = os.fspath(urdf)
        try:
            with open(path, encoding="utf-8") as fh:
                return fh.read()
        except OSError as err:
            raise ValueError(f"urdf: cannot read the file {path!r} ({err.strerror})") from None
    if not isinstance(urdf, str):
        raise TypeError(f"urdf must be URDF text or a path to a URDF file, got "
                        f"{type(urdf).__name__}")
    return urdf


def serial_chain_from_urdf(urdf, end_link: str, dtype=None):
    """``pytorch_kinematics.SerialChain`` of ``urdf`` to ``end_link``, exact in ``dtype``.

    ``urdf`` is the URDF text or a path to a URDF file. pytorch-kinematics parses a joint's
    ``rpy`` in float32, so a float64 chain built by
    ``build_serial_chain_from_urdf(...).to(float64)`` has rotations off orthonormal by
    about 3e-8, and its joint axes are float32 too. Here every joint origin and axis is
    set again from the URDF text in float64. The parser's "Unknown tag" lines (for tags a
    chain does not need, such as ``<transmission>``) are not printed.
    """
    import xml.etree.ElementTree as ET

    import pytorch_kinematics as pk
    import torch

    dtype = torch.float64 if dtype is None else dtype
    urdf = _urdf_text(urdf)
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as err:
        raise ValueError(f"urdf is not valid XML ({err})") from None
    links = [link.get("name") for link in root.findall("link")]
    if end_link not in links:
        raise ValueError(f"end_link {end_link!r} is not a link of the URDF (links: {links})")
    chain = _quietly(pk.build_chain_from_urdf, urdf)
    origins, axes = {}, {}
    for joint in root.findall("joint"):  # (a <transmission> names joints too)
        o = joint.find("origin")
        xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
        rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
        origins[joint.get("name")] = (xyz, rpy)
        a = joint.find("axis")
        if a is not None and a.get("xyz") is not None:
            axes[joint.get("name")] = [float(v) for v in a.get("xyz").split()]

    def visit(frame):
        name = frame.joint.name
        if name in origins:
            xyz, rpy = origins[name]
            M = torch.eye(4, dtype=torch.float64)
            M[:3, :3] = torch.tensor(_rpy_matrix(rpy), dtype=torch.float64)
            M[:3, 3] = torch.tensor(xyz, dtype=torch.float64)
            frame.joint.offset = pk.Transform3d(matrix=M.unsqueeze(0), dtype=torch.float64)
        # the axis too: pytorch-kinematics parsed and normalised it in float32
        axis = (torch.tensor(axes[name], dtype=torch.float64) if name in axes
                else frame.joint.axis.to(torch.float64))
        frame.joint.axis = axis / axis.norm()
        if frame.link.offset is not None:
            frame.link.offset = frame.link.offset.to("cpu", dtype=torch.float64)
        for child in frame.children:
            visit(child)

    visit(chain._root)
    return pk.SerialChain(pk.Chain(chain._root, dtype=torch.float64), end_link,
                          dtype=torch.float64).to(dtype=dtype)
