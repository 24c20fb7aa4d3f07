"""Kinematics-only robot descriptions built from published DH tables (URDF strings)."""

from __future__ import annotations

import math

__all__ = ["PANDA_DH", "dh_to_urdf", "panda_urdf"]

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


def dh_to_urdf(name: str, dh, num_revolute: int) -> str:
    """URDF of a serial chain from modified DH rows ``(a, d, alpha)``.

    ``T_i = Rot_x(alpha) Trans_x(a) Rot_z(theta_i) Trans_z(d)`` equals a URDF joint with
    ``rpy = (alpha, 0, 0)`` and ``xyz = Rot_x(alpha) (a, 0, d)`` about its z axis. Rows past
    ``num_revolute`` become fixed joints. Links are named ``link0 .. linkN``.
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
    parts.append("</robot>")
    return "\n".join(parts)


def panda_urdf() -> str:
    """Kinematics-only URDF of the Franka Panda (7 joints, links ``link0``..``link8``)."""
    return dh_to_urdf("panda", PANDA_DH, 7)
