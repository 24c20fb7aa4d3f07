"""Contact frames and the maps from contact forces to measurements (paper eq. 1, P_k).

A contact force is given in its contact frame as ``f_k = [f_n, f_t1, f_t2]``: ``f_n`` along
the *force normal* (the direction in which the environment pushes the measured body) and
two tangents. With a growth-distance result where the measured (held) body is body i, the
force normal is ``-result.normal``; where it is body j, it is ``+result.normal``.
"""

from __future__ import annotations

import torch

from .._validation import check_float_tensor, check_same_dtype_device
from ..geometry.pose import quaternion_to_matrix

__all__ = ["contact_frame", "wrench_map", "joint_torque_map"]


def contact_frame(normal: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
    """Orthonormal contact frames ``[n, t1, t2]`` (as columns) for unit normals.

    The frame is the minimal rotation taking a reference axis ``e`` (default ``+z``) to
    ``n``, applied to ``(e, e1, e2)`` with ``(e1, e2, e)`` right-handed: for ``e = z``,
    ``t1 = (1 - nx^2/(1+nz), -nx ny/(1+nz), -nx)``, ``t2 = (-nx ny/(1+nz), 1 - ny^2/(1+nz), -ny)``.
    It is smooth (and so are its derivatives) everywhere except at ``n = -e``: no tangent
    field on the sphere can be continuous everywhere (hairy-ball theorem). Within 1e-3 rad
    of ``-e`` the frame of the antipodal chart is used instead, so that values and gradients
    stay finite. Friction cones are symmetric about ``n``, so predicted measurements
    ``P f`` and the force layer's optimum do not depend on the choice of tangents.

    Args:
        normal: (... x 3) unit normals (normalised again here).
        reference: optional (3,) axis ``e``; pick one away from the normals you expect.

    Returns:
        (... x 3 x 3) rotation matrices whose columns are ``n, t1, t2`` (``t1 x t2 = n``).
    """
    check_float_tensor("normal", normal, last_dims=(3,))
    n = normal / normal.norm(dim=-1, keepdim=True)
    if reference is None:
        Q = None
    else:
        check_float_tensor("reference", reference, last_dims=(3,))
        check_same_dtype_device("normal", normal, reference=reference)
        e = reference / reference.norm()
        # a rotation Q taking +z to e; work in Q^T coordinates, where e is +z
        Q = _frame_about_z(e.unsqueeze(0), chart_only=True)[0]
        n = n @ Q  # Q^T n
    F = _frame_about_z(n)
    if Q is not None:
        F = Q @ F
    return F


def _frame_about_z(n: torch.Tensor, chart_only: bool = False) -> torch.Tensor:
    nx, ny, nz = n.unbind(-1)
    near_south = nz < -1.0 + 5e-7  # within ~1e-3 rad of -z
    if chart_only:
        near_south = torch.zeros_like(near_south)
    # north chart (reference +z), with a safe denominator on the masked side
    # (1 - x forms: they stay on forward-mode AD's fast path, see _validation.scale)
    a = torch.reciprocal(torch.where(near_south, torch.ones_like(nz), 1.0 - torch.neg(nz)))
    t1 = torch.stack((1 - nx * nx * a, -nx * ny * a, -nx), -1)
    t2 = torch.stack((-nx * ny * a, 1 - ny * ny * a, -ny), -1)
    # south chart (reference -z) for normals next to -z
    b = torch.reciprocal(torch.where(near_south, 1.0 - nz, torch.ones_like(nz)))
    s1 = torch.stack((1 - nx * nx * b, -nx * ny * b, nx), -1)
    s2 = torch.stack((nx * ny * b, -(1 - ny * ny * b), -ny), -1)
    m = near_south.unsqueeze(-1)
    t1 = torch.where(m, s1, t1)
    t2 = torch.where(m, s2, t2)
    return torch.stack((n, t1, t2), dim=-1)


def wrench_map(point: torch.Tensor, force_normal: torch.Tensor, sensor_pose: torch.Tensor,
               reference: torch.Tensor | None = None) -> torch.Tensor:
    """``P_k`` (... x 6 x 3): contact force ``[f_n, f_t1, f_t2]`` -> force/torque reading.

    Sign convention (MuJoCo's ``force``/``torque`` sensors, checked against MuJoCo in the
    tests): the reading is the wrench that the environment applies on the held body through
    the contact, *negated*, referred to the sensor site and expressed in the sensor frame::

        reading = -[ R_s^T f_w ;  R_s^T ((c - p_s) x f_w) ],   f_w = C(n) f_k

    where ``C(n) = contact_frame(n)``, ``c`` is the contact point and ``(p_s, R_s)`` the sensor
    pose. Force rows come first, then torque rows.

    Args:
        point: (... x 3) contact points (world).
        force_normal: (... x 3) direction of the normal force on the held body (world).
        sensor_pose: (... x 7) sensor site poses (world), broadcast.
        reference: tangent reference axis, see :func:`contact_frame`.
    """
    check_float_tensor("point", point, last_dims=(3,))
    check_float_tensor("sensor_pose", sensor_pose, last_dims=(7,))
    check_same_dtype_device("point", point, force_normal=force_normal, sensor_pose=sensor_pose)
    C = contact_frame(force_normal, reference)  # (..., 3, 3)
    Rs = quaternion_to_matrix(sensor_pose[..., 3:])
    RsT = Rs.transpose(-1, -2)
    r = point - sensor_pose[..., :3]
    cross = torch.linalg.cross(r.unsqueeze(-2), C.transpose(-1, -2)).transpose(-1, -2)  # r x C
    force_rows = RsT @ C
    torque_rows = RsT @ cross
    return -torch.cat((force_rows, torque_rows), dim=-2)


def joint_torque_map(chain, q: torch.Tensor, link: str, point_local: torch.Tensor,
                     force_normal: torch.Tensor, reference: torch.Tensor | None = None):
    """``P_k`` (B x N x 3): contact force ``[f_n, f_t1, f_t2]`` -> joint torques ``J_c^T f``.

    ``tau = J_c(q)^T f_w`` with ``J_c`` the (3 x N) world-frame translational Jacobian of the
    contact point on ``link`` and ``f_w = C(n) f_k`` the contact force on the link (world).
    Joints after ``link`` get zero rows.

    Args:
        chain: a ``pytorch_kinematics.SerialChain`` (e.g. from
            ``torchgpe.forces.robots.panda_urdf()``), in the dtype of ``q``.
        q: (B x N) joint angles (pytorch-kinematics takes one batch dimension).
        link: name of the link carrying the contact.
        point_local: (B x 3) or (3,) contact point in that link's frame.
        force_normal: (B x 3) or (3,) direction of the normal force on the link (world).
    """
    import pytorch_kinematics as pk

    check_float_tensor("q", q, min_ndim=2)
    if q.ndim != 2:
        raise ValueError(f"q must have shape (B, N) (one batch dimension), got {tuple(q.shape)}")
    check_float_tensor("point_local", point_local, last_dims=(3,))
    check_same_dtype_device("q", q, point_local=point_local, force_normal=force_normal)
    names = chain.get_joint_parameter_names()
    sub = pk.SerialChain(chain, link).to(dtype=q.dtype, device=q.device)  # from the root
    k = len(sub.get_joint_parameter_names())
    if sub.get_joint_parameter_names() != names[:k]:  # pragma: no cover - serial chains
        raise ValueError(f"link {link!r} is not on the chain's joint path")
    B = q.shape[0]
    loc = point_local.expand(B, 3)
    J = sub.jacobian(q[:, :k], locations=loc)[:, :3]  # (B, 3, k), world frame
    C = contact_frame(force_normal.expand(B, 3), reference)
    out = J.transpose(-1, -2) @ C  # (B, k, 3)
    if k < len(names):
        out = torch.cat((out, out.new_zeros(B, len(names) - k, 3)), dim=1)
    return out


# ------------------------------------------------------------------ tangents (forward mode)
# k directions at once (tangents of a (..., *C) value are (..., k, *C)), for the
# estimator's lean Jacobian; checked against forward-mode AD of the functions above.

def _chart_tangent(nx, ny, dnx, dny, c, dc, south: bool):
    """Tangents of the two frame columns of one chart, ``c = 1 / (1 -+ nz)``."""
    sxy = dnx * ny * c + nx * dny * c + nx * ny * dc  # d(nx ny c)
    dxx = 2 * nx * dnx * c + nx * nx * dc
    dyy = 2 * ny * dny * c + ny * ny * dc
    if not south:
        return (torch.stack((-dxx, -sxy, -dnx), -1), torch.stack((-sxy, -dyy, -dny), -1))
    return (torch.stack((-dxx, -sxy, dnx), -1), torch.stack((sxy, dyy, -dny), -1))


def contact_frame_tangent(normal: torch.Tensor, d_normal: torch.Tensor):
    """:func:`contact_frame` (default reference) of ``normal (..., 3)`` and its tangents
    (..., k, 3, 3) along ``d_normal (..., k, 3)``."""
    nrm = normal.norm(dim=-1, keepdim=True)
    n = normal / nrm
    nk = n.unsqueeze(-2)
    dn = (d_normal - nk * (nk * d_normal).sum(-1, keepdim=True)) / nrm.unsqueeze(-2)
    F = _frame_about_z(n)
    nx, ny, nz = (c.unsqueeze(-1) for c in n.unbind(-1))  # (..., 1)
    dnx, dny, dnz = dn.unbind(-1)  # (..., k)
    near_south = nz < -1.0 + 5e-7
    a = torch.reciprocal(torch.where(near_south, torch.ones_like(nz), 1.0 + nz))
    b = torch.reciprocal(torch.where(near_south, 1.0 - nz, torch.ones_like(nz)))
    t1, t2 = _chart_tangent(nx, ny, dnx, dny, a, -a * a * dnz, False)
    s1, s2 = _chart_tangent(nx, ny, dnx, dny, b, b * b * dnz, True)
    m = near_south.unsqueeze(-1)
    dF = torch.stack((dn, torch.where(m, s1, t1), torch.where(m, s2, t2)), dim=-1)
    return F, dF


def wrench_map_tangent(point: torch.Tensor, force_normal: torch.Tensor,
                       sensor_pose: torch.Tensor, d_point: torch.Tensor,
                       d_normal: torch.Tensor):
    """:func:`wrench_map` (default reference) and its tangents (..., k, 6, 3) along
    ``d_point, d_normal (..., k, 3)``, the sensor pose held fixed."""
    C, dC = contact_frame_tangent(force_normal, d_normal)
    RsT = quaternion_to_matrix(sensor_pose[..., 3:]).transpose(-1, -2)
    r = point - sensor_pose[..., :3]

    def cross_cols(v, M):  # v x (each column of M); v (..., 3), M (..., 3, 3)
        return torch.linalg.cross(v.unsqueeze(-2), M.transpose(-1, -2)).transpose(-1, -2)

    P = -torch.cat((RsT @ C, RsT @ cross_cols(r, C)), dim=-2)
    RsTk = RsT.unsqueeze(-3)
    d_torque = cross_cols(d_point, C.unsqueeze(-3)) + cross_cols(r.unsqueeze(-2), dC)
    dP = -torch.cat((RsTk @ dC, RsTk @ d_torque), dim=-2)
    return P, dP
