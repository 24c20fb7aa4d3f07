"""Measurement models: contact features -> the matrices ``P_k`` of predicted readings."""

from __future__ import annotations

import threading
from typing import Protocol, runtime_checkable

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor
from ..forces.maps import joint_torque_map, wrench_map, wrench_map_tangent
from ..geometry.pose import pose_compose, pose_inverse, quaternion_to_matrix

__all__ = ["Sensor", "WrenchReadout", "WristForceTorqueSensor", "JointTorqueSensor",
           "LinkContactJointTorqueSensor"]


@runtime_checkable
class Sensor(Protocol):
    """What :class:`~torchgpe.estimation.ContactModel` needs of a measurement model.

    A reading is linear in the contact forces, ``gamma = P f`` (Problem 1). The per-step
    data the estimator is given (``frames``, the ``frame_poses`` argument) are whatever
    poses the holding frame: its poses (``frame_dim = 7``), or joint angles
    (:class:`JointTorqueSensor`).

    Attributes:
        num_measurements: ``n``, the length of one step's reading.
        frame_dim: the last dimension of the per-step data.

    Methods:
        frame_pose(frames): (..., 7) world pose of the holding frame.
        __call__(point, force_normal, frames): ``P (..., n, 3m)`` from world contact points
            and force normals (..., m, 3).
        linearize(point, force_normal, frames, d_point, d_normal) (optional): ``P`` and its
            tangents (..., k, n, 3m); without it the estimator's Jacobian takes forward-mode
            AD through ``__call__``.
        readout(frames) (optional, :class:`WrenchReadout`): the reading as a linear map of
            the contact wrench at one frame. A sensor that has it runs on the compiled path.
    """

    num_measurements: int
    frame_dim: int

    def frame_pose(self, frames: torch.Tensor) -> torch.Tensor: ...

    def __call__(self, point: torch.Tensor, force_normal: torch.Tensor,
                 frames: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class WrenchReadout(Protocol):
    """A :class:`Sensor` whose reading is a linear map of the contact wrench at one frame:
    the capability the compiled path reads (:mod:`torchgpe.backend`).

    ``readout(frames)`` returns ``(wrench_pose, A, feature_pose)`` for the per-step data
    ``frames (..., frame_dim)``:

    - ``wrench_pose (..., 7)``: the frame whose wrench ``w = (force, torque)`` the sensor
      reads, in MuJoCo's sign (:func:`torchgpe.forces.wrench_map`);
    - ``A (..., n, 6)``, or None for the wrench itself (``n = 6``): ``reading = A w``;
    - ``feature_pose (..., 7)``, or None: the frame the contact points and normals are
      expressed in (None: the world).

    The compiled model then computes ``A w`` in C, so ``readout`` must describe what the
    sensor's ``__call__`` computes: ``P(point, normal, frames) f == A (wrench of f at
    wrench_pose)``. The suite checks this for every built-in sensor, and the tutorial
    "A sensor of your own" shows one written from scratch.
    """

    def readout(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None,
                                                      torch.Tensor | None]: ...


class WristForceTorqueSensor(nn.Module):
    """A 6-axis force/torque sensor rigidly attached to the frame that holds the object.

    Its pose at each step is ``pose_compose(frame_pose, offset)``; readings follow MuJoCo's
    sign (:func:`torchgpe.forces.wrench_map`): force rows, then torque rows, in the sensor
    frame. The per-step data it takes (``frames``) are the holding frame's poses (..., 7).

    Args:
        offset: (7,) sensor pose in the holding frame; default identity.
    """

    num_measurements = 6
    frame_dim = 7

    def __init__(self, offset: torch.Tensor | None = None):
        super().__init__()
        if offset is not None:
            offset = as_tensor(offset)
            check_float_tensor("offset", offset, last_dims=(7,))
            if offset.ndim != 1:
                raise ValueError(f"offset must have shape (7,), got {tuple(offset.shape)}")
            offset = offset.detach().clone()
        self.register_buffer("offset", offset)

    def frame_pose(self, frames: torch.Tensor) -> torch.Tensor:
        """The holding frame's poses: the per-step data themselves."""
        return frames

    def sensor_pose(self, frame_pose: torch.Tensor) -> torch.Tensor:
        if self.offset is None:
            return frame_pose
        return pose_compose(frame_pose, self.offset.to(frame_pose.dtype).expand(frame_pose.shape))

    def forward(self, point: torch.Tensor, force_normal: torch.Tensor,
                frame_pose: torch.Tensor) -> torch.Tensor:
        """``P`` (..., 6, 3m) from points and normals (..., m, 3), frame poses (..., 7)."""
        s = self.sensor_pose(frame_pose).unsqueeze(-2)  # (..., 1, 7)
        Pk = wrench_map(point, force_normal, s.expand(point.shape[:-1] + (7,)))  # (..., m, 6, 3)
        return Pk.transpose(-3, -2).reshape(Pk.shape[:-3] + (6, 3 * Pk.shape[-3]))


    def linearize(self, point: torch.Tensor, force_normal: torch.Tensor,
                  frame_pose: torch.Tensor, d_point: torch.Tensor, d_normal: torch.Tensor):
        """``P`` and its tangents (..., k, 6, 3m) along ``d_point, d_normal (..., k, m, 3)``
        (the frame held fixed), in closed form: the estimator's lean Jacobian."""
        m = point.shape[-2]
        s = self.sensor_pose(frame_pose).unsqueeze(-2).expand(point.shape[:-1] + (7,))
        Pk, dPk = wrench_map_tangent(point, force_normal, s, d_point.movedim(-3, -2),
                                     d_normal.movedim(-3, -2))  # (..., m, 6, 3), (..., m, k, 6, 3)
        P = Pk.transpose(-3, -2).reshape(Pk.shape[:-3] + (6, 3 * m))
        dP = dPk.permute(*range(dPk.ndim - 4), -3, -2, -4, -1)  # (..., k, 6, m, 3)
        return P, dP.reshape(dP.shape[:-2] + (3 * m,))

    def readout(self, frame_pose: torch.Tensor):
        """The reading as a linear map of the wrench at one frame, for the compiled path:
        ``(wrench_pose (..., 7), A, feature_pose)`` with ``reading = A w``; here the sensor's
        pose, ``A = None`` (the wrench itself) and ``feature_pose = None`` (the contact
        features are in the world)."""
        return self.sensor_pose(frame_pose), None, None


def _values_only(q: torch.Tensor) -> bool:
    """Whether nothing differentiates through ``q`` (no grad mode or no grad, no dual)."""
    import torch.autograd.forward_ad as fwAD

    if torch.is_grad_enabled() and q.requires_grad:
        return False
    return fwAD.unpack_dual(q).tangent is None


class JointTorqueSensor(nn.Module):
    """Joint torques of a serial chain, from contacts on one of its links (``tau = J_c^T f``).

    The per-step data (``frames``) are joint angles ``q (..., N)``; the holding frame is
    ``link``, posed by forward kinematics, so an object attached to the link (or the link's
    own geometry) follows ``q``. Through pytorch-kinematics (one batch dimension: leading
    dimensions are flattened), see :func:`torchgpe.forces.joint_torque_map`.

    Args:
        chain: a ``pytorch_kinematics.SerialChain`` in the model's dtype (e.g. from
            :func:`torchgpe.forces.robots.panda_urdf`).
        link: name of the link that carries the contacts.
    """

    def __init__(self, chain, link: str):
        super().__init__()
        names = chain.get_joint_parameter_names()
        if link not in chain.get_link_names():
            raise ValueError(f"link {link!r} is not in the chain (links: {chain.get_link_names()})")
        self.chain, self.link = chain, link
        self.num_measurements = self.frame_dim = len(names)
        self._memo, self._memo_lock = [], threading.Lock()

    def _values(self, q: torch.Tensor):
        """``(pose (..., 7), A (..., N, 6))`` for values-only use (no autograd through
        ``q``): computed once per distinct row of an expanded ``q`` and remembered for the
        last few joint-angle tensors, since an estimator's every iteration reads the same
        ones. The memo holds a copy of each ``q`` and compares values (with shape, dtype
        and device), so a new tensor that reuses a freed one's storage, or an edit that
        bypasses the version counter, is never taken for another configuration."""
        q = q.detach()
        with self._memo_lock:
            for saved, hit in self._memo:
                if (saved.shape == q.shape and saved.dtype == q.dtype
                        and saved.device == q.device and torch.equal(saved, q)):
                    return hit
        # one row per distinct value: broadcast (stride-0) dimensions computed once
        index = tuple(slice(0, 1) if (st == 0 and sz > 1) else slice(None)
                      for sz, st in zip(q.shape[:-1], q.stride()[:-1]))
        pose, A = self._wrench_to_torque(q[index])
        hit = (pose.expand(q.shape[:-1] + (7,)),
               A.expand(q.shape[:-1] + (self.frame_dim, 6)))
        with self._memo_lock:
            self._memo.append((q.clone(), hit))
            del self._memo[:-8]
        return hit

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_memo"], state["_memo_lock"] = [], None
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self._memo, self._memo_lock = [], threading.Lock()

    def frame_pose(self, q: torch.Tensor) -> torch.Tensor:
        """(..., 7) world pose of ``link`` at joint angles ``q (..., N)``."""
        import pytorch_kinematics as pk

        check_float_tensor("q", q, last_dims=(self.frame_dim,))
        if _values_only(q):
            return self._values(q)[0]
        flat = q.reshape(-1, self.frame_dim)
        T = self.chain.forward_kinematics(flat, end_only=False)[self.link].get_matrix()
        pose = torch.cat((T[:, :3, 3], pk.matrix_to_quaternion(T[:, :3, :3])), -1)
        return pose.reshape(q.shape[:-1] + (7,))

    def forward(self, point: torch.Tensor, force_normal: torch.Tensor,
                q: torch.Tensor) -> torch.Tensor:
        """``P`` (..., N, 3m) from world points and normals (..., m, 3) and ``q (..., N)``."""
        pose = self.frame_pose(q).unsqueeze(-2)  # (..., 1, 7)
        R = quaternion_to_matrix(pose[..., 3:])
        local = (R.transpose(-1, -2) @ (point - pose[..., :3]).unsqueeze(-1)).squeeze(-1)
        m = point.shape[-2]
        lead = point.shape[:-2]
        qm = q.unsqueeze(-2).expand(lead + (m, self.frame_dim)).reshape(-1, self.frame_dim)
        Pk = joint_torque_map(self.chain, qm, self.link, local.reshape(-1, 3),
                              force_normal.reshape(-1, 3))  # (B m, N, 3)
        Pk = Pk.reshape(lead + (m, self.frame_dim, 3))
        return Pk.transpose(-3, -2).reshape(lead + (self.frame_dim, 3 * m))

    def _wrench_to_torque(self, q: torch.Tensor):
        """The link's world pose (..., 7) and ``A (..., N, 6)``, with ``tau = A w`` for a
        wrench ``w`` read at the link frame (:func:`~torchgpe.forces.wrench_map`'s sign):
        ``A = -J^T blockdiag(R, R)``, ``J`` the link's geometric Jacobian (world frame, at
        its origin) and ``R`` its orientation."""
        import pytorch_kinematics as pk

        flat = q.reshape(-1, self.frame_dim)
        T = self.chain.forward_kinematics(flat, end_only=False)[self.link].get_matrix()
        R = T[:, :3, :3]
        pose = torch.cat((T[:, :3, 3], pk.matrix_to_quaternion(R)), -1)
        sub = self._sub_chain()
        k = len(sub.get_joint_parameter_names())
        J = sub.jacobian(flat[:, :k])  # (B, 6, k), world frame, at the link origin
        Jt = J.transpose(-1, -2)
        A = -torch.cat((Jt[..., :3] @ R, Jt[..., 3:] @ R), -1)  # (B, k, 6)
        if k < self.frame_dim:
            A = torch.cat((A, A.new_zeros(A.shape[0], self.frame_dim - k, 6)), -2)
        return (pose.reshape(q.shape[:-1] + (7,)),
                A.reshape(q.shape[:-1] + (self.frame_dim, 6)))

    def _sub_chain(self):
        import pytorch_kinematics as pk

        sub = getattr(self, "_sub", None)
        if sub is None or sub.dtype != self.chain.dtype:
            sub = pk.SerialChain(self.chain, self.link).to(dtype=self.chain.dtype,
                                                           device=self.chain.device)
            self._sub = sub
        return sub

    def linearize(self, point: torch.Tensor, force_normal: torch.Tensor, q: torch.Tensor,
                  d_point: torch.Tensor, d_normal: torch.Tensor):
        """``P`` (..., N, 3m) and its tangents (..., k, N, 3m) along ``d_point, d_normal
        (..., k, m, 3)`` (``q`` held fixed), in closed form: the link's Jacobian maps the
        wrench at the link frame to the joints, so one Jacobian per step serves every
        contact and direction (the estimator's lean Jacobian)."""
        m = point.shape[-2]
        pose, A = self._values(q) if _values_only(q) else self._wrench_to_torque(q)
        s = pose.unsqueeze(-2).expand(point.shape[:-1] + (7,))
        Pk, dPk = wrench_map_tangent(point, force_normal, s, d_point.movedim(-3, -2),
                                     d_normal.movedim(-3, -2))  # (..., m, 6, 3), (..., m, k, 6, 3)
        Pw = Pk.transpose(-3, -2).reshape(Pk.shape[:-3] + (6, 3 * m))
        dPw = dPk.permute(*range(dPk.ndim - 4), -3, -2, -4, -1)  # (..., k, 6, m, 3)
        dPw = dPw.reshape(dPw.shape[:-2] + (3 * m,))
        return A @ Pw, A.unsqueeze(-3) @ dPw

    def readout(self, q: torch.Tensor):
        """The torques as a linear map of the wrench at the link frame, for the compiled
        path: ``(link pose (..., 7), A (..., N, 6), None)``, ``tau = A w`` with ``A =
        -J^T blockdiag(R, R)`` (pytorch-kinematics, once per distinct ``q``)."""
        pose, A = self._values(q)
        return pose, A, None

    def extra_repr(self) -> str:
        return f"link={self.link!r}, joints={self.frame_dim}"


class LinkContactJointTorqueSensor(nn.Module):
    """Joint torques from contacts between a robot link and an uncertain object elsewhere
    (external contact localisation, Sec. II).

    Here the estimator's "object" is the thing whose pose is unknown (a post on a table,
    its pose ``parameterization(xi)`` in the world) and its "environment" is the link's
    geometry, in the link frame (``environment_pose`` the identity). The holding frame of
    step ``t`` is then the world seen from the link, ``FK(q_t)^-1``, so that the object's
    pose in the link frame is ``FK(q_t)^-1 parameterization(xi)``. The torques are those
    of the force the object applies on the link, ``tau = J_c^T f_link`` with
    ``f_link = -f_object``.

    Args:
        chain: a ``pytorch_kinematics.SerialChain`` in the model's dtype.
        link: name of the link that touches the object.
    """

    def __init__(self, chain, link: str):
        super().__init__()
        self.torques = JointTorqueSensor(chain, link)
        self.num_measurements = self.frame_dim = self.torques.frame_dim

    def link_pose(self, q: torch.Tensor) -> torch.Tensor:
        """(..., 7) world pose of the link at ``q (..., N)``."""
        return self.torques.frame_pose(q)

    def frame_pose(self, q: torch.Tensor) -> torch.Tensor:
        """(..., 7) the world's pose in the link frame, ``FK(q)^-1``."""
        return pose_inverse(self.link_pose(q))

    def _to_world(self, point, force_normal, q):
        pose = self.link_pose(q).unsqueeze(-2)
        R = quaternion_to_matrix(pose[..., 3:])
        world = pose[..., :3] + (R @ point.unsqueeze(-1)).squeeze(-1)
        return world, (R @ force_normal.unsqueeze(-1)).squeeze(-1), R

    def forward(self, point: torch.Tensor, force_normal: torch.Tensor,
                q: torch.Tensor) -> torch.Tensor:
        """``P`` (..., N, 3m) from points and the force normals on the object (..., m, 3),
        both in the link frame, and ``q (..., N)``."""
        world, normal, _ = self._to_world(point, force_normal, q)
        return -self.torques(world, normal, q)

    def linearize(self, point, force_normal, q, d_point, d_normal):
        """``P`` and its tangents (..., k, N, 3m) along ``d_point, d_normal (..., k, m, 3)``
        (link frame, ``q`` held fixed), in closed form."""
        world, normal, R = self._to_world(point, force_normal, q)
        Rk = R.unsqueeze(-4)  # (..., 1, 1, 3, 3) against (..., k, m, 3)
        dw = (Rk @ d_point.unsqueeze(-1)).squeeze(-1)
        dn = (Rk @ d_normal.unsqueeze(-1)).squeeze(-1)
        P, dP = self.torques.linearize(world, normal, q, dw, dn)
        return -P, -dP

    def readout(self, q: torch.Tensor):
        """The torques as a linear map of the wrench at the link frame, for the compiled
        path: ``(link pose, -A, link pose)``: the contact features are in the link frame,
        and the torques are those of the force on the link (:meth:`JointTorqueSensor.readout`)."""
        pose, A = self.torques._values(q)
        return pose, -A, pose

    def extra_repr(self) -> str:
        return f"link={self.torques.link!r}, joints={self.frame_dim}"
