"""External contact localisation: the simulated Panda touches a post of unknown pose.

A rectangular post stands on a table at an unknown planar pose ``xi = (dx, dy, dyaw)``
about its nominal pose (uniform in +-5 cm and +-30 deg). The arm of
:mod:`torchgpe.datasets.panda` makes up to three guarded moves with its hand, planned from
the nominal pose only: towards the post from the front (+x), then from either side (+y,
-y). Each stops when the external joint torques pass a threshold and settles; MuJoCo
simulates the sharp boxes.

The hand's collision geometry is its convex hull, modelled as a rounded box: the smooth
body of :func:`hand_geometry` (a box's 8 vertices at ``p`` = :data:`HAND_P`, centred
:data:`HAND_CENTRE` in the gripper frame), which MuJoCo gets as a 2000-point mesh of its
surface. A rounded hull touches the post's edges and faces at points, where a flat-faced
box would touch them along lines. Only the hand and the post collide. Each settled contact gives the 7 external joint torques
(``qfrc_constraint``), the joint angles and, for scoring only, MuJoCo's centre of pressure
(the contact points weighted by their normal forces). Requires ``mujoco`` and
``pytorch_kinematics``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .._optional import require
from ..estimation.parameterization import PlanarGraspOffset
from .panda import (ARM_OPTION, HOME_Q, _vec, arm_actuators_xml, arm_guarded_move, arm_xml,
                    panda_chain)
from .peg_in_hole import NoisyReadings, _mesh_xml

__all__ = ["PostSpec", "HAND_BOX", "HAND_P", "HAND_CENTRE", "hand_geometry", "localisation_scene_xml",
           "simulate_contacts", "LocalisationDataset", "generate_localisation_datasets",
           "localisation_model", "post_prior", "hand_surface"]

HAND_BOX = (0.024, 0.08, 0.024)  # half extents of the hull's 8 vertices (m)
HAND_P = 6.0  # their support exponent: the hull is 26% larger than the box along its axes
HAND_HALF_THICKNESS = 4 ** (1 / HAND_P) * HAND_BOX[0]
HAND_CENTRE = (0.0, 0.0, 0.05)  # in the gripper frame (its z points back to the flange)
MAX_SHIFT, MAX_YAW_DEG = 0.05, 30.0


@dataclass(frozen=True)
class Probe:
    """A guarded move of the gripper frame: start position (world), yaw (rad), direction."""

    start: tuple[float, float, float]
    yaw: float
    direction: tuple[float, float, float]


@dataclass
class PostSpec:
    """The post (a box standing on the table) and the probing moves.

    Attributes:
        half_extents: (3,) of the post (m).
        nominal: (7,) the post's nominal world pose (its centre).
        friction: Coulomb friction of the hand and the post (also the estimator's).
        probes: the guarded moves, in order (``k`` contacts use the first ``k``).
    """

    half_extents: tuple[float, float, float] = (0.03, 0.02, 0.1)
    nominal: np.ndarray = field(default_factory=lambda: np.array(
        [0.6, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]))
    friction: float = 0.5
    probes: tuple[Probe, ...] = ()

    def __post_init__(self):
        if not self.probes:
            x, y, z = self.nominal[:3]
            clear = MAX_SHIFT + max(self.half_extents[:2]) + HAND_HALF_THICKNESS + 0.015
            height = z + 0.5 * self.half_extents[2] - HAND_CENTRE[2]  # the hand at 3/4 height
            self.probes = (Probe((x - clear, y, height), 0.0, (1.0, 0.0, 0.0)),
                           Probe((x, y - clear, height), math.pi / 2, (0.0, 1.0, 0.0)),
                           Probe((x, y + clear, height), math.pi / 2, (0.0, -1.0, 0.0)))

    def parameterization(self, dtype=torch.float64) -> PlanarGraspOffset:
        """``xi -> `` the post's world pose: a shift in the table plane and a yaw about
        its vertical axis, about the nominal pose."""
        return PlanarGraspOffset(torch.tensor(self.nominal, dtype=dtype), closing_axis=2)

    def vertices(self) -> np.ndarray:
        a, b, c = self.half_extents
        return np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)])


def _box_geom(name, half, pos, mu, extra=""):
    return (f'<geom name="{name}" type="box" size="{_vec(half)}" pos="{_vec(pos)}" '
            f'friction="{mu} 0.005 0.0001" solref="0.004 1" {extra}/>')


def hand_geometry(dtype=torch.float64):
    """The hand's hull: a :class:`~torchgpe.geometry.SupportGeometry` in its own frame
    (centred :data:`HAND_CENTRE` in the gripper frame)."""
    from ..geometry import SupportGeometry

    return SupportGeometry.box(torch.tensor(HAND_BOX, dtype=dtype), p=HAND_P)


def localisation_scene_xml(spec: PostSpec, post_pose: np.ndarray,
                           timestep: float = 0.001) -> str:
    """MJCF of the arm, its hand's hull and the post at ``post_pose`` (7,)."""
    mu = spec.friction
    with torch.no_grad():
        hull = hand_geometry().surface_points(2000).numpy()
    hand = (f'<geom name="hand_hull" type="mesh" mesh="hand_hull" pos="{_vec(HAND_CENTRE)}" '
            f'friction="{mu} 0.005 0.0001" solref="0.004 1" mass="0"/>')
    post = _box_geom("post", spec.half_extents, (0, 0, 0), mu)
    return f"""
<mujoco model="panda_contact_localisation">
  {ARM_OPTION.format(timestep=timestep)}
  <asset>{_mesh_xml("hand_hull", hull)}</asset>
  <worldbody>
    <body name="post" pos="{_vec(post_pose[:3])}" quat="{_vec(post_pose[3:])}">{post}</body>
    {arm_xml(hand)}
  </worldbody>
  <actuator>{arm_actuators_xml()}</actuator>
</mujoco>"""


def _centre_of_pressure(model, data) -> np.ndarray:
    mujoco = require("mujoco", "simulating touches")

    f6, total, point = np.zeros(6), 0.0, np.zeros(3)
    for i in range(data.ncon):
        mujoco.mj_contactForce(model, data, i, f6)
        total += f6[0]
        point += f6[0] * data.contact[i].pos
    return point / total


def simulate_contacts(spec: PostSpec, xi: np.ndarray, num_contacts: int = 3, *, chain=None,
                      force_threshold: float = 15.0, speed: float = 0.02,
                      slow_speed: float = 0.002,
                      settle_s: float = 0.4, max_travel: float = 0.14):
    """The first ``num_contacts`` guarded moves against the post at offset ``xi`` (3,),
    each fast (``speed``) to the first touch, back 3 mm, then slowly (``slow_speed``) until
    the external force estimated from the torques passes ``force_threshold`` (N).

    Returns ``(tau (k, 7), q (k, 7), contact_point (k, 3), num_contacts (k,))``.
    """
    mujoco = require("mujoco", "simulating touches")

    chain = panda_chain() if chain is None else chain
    pose = spec.parameterization()(torch.as_tensor(xi, dtype=torch.float64)).numpy()
    model = mujoco.MjModel.from_xml_string(localisation_scene_xml(spec, pose))
    q_prev = torch.as_tensor(HOME_Q, dtype=torch.float64)
    taus, qs, points, ncon = [], [], [], []
    for probe in spec.probes[:num_contacts]:
        half = 0.5 * probe.yaw
        start = np.array(probe.start + (math.cos(half), 0.0, 0.0, math.sin(half)))
        data, q_prev = arm_guarded_move(model, chain, start, probe.direction, q_prev,
                                        force_threshold=force_threshold, speed=speed,
                                        slow_speed=slow_speed,
                                        settle_s=settle_s, max_travel=max_travel,
                                        waypoint=1e-3)
        taus.append(data.qfrc_constraint.copy())
        qs.append(data.qpos.copy())
        points.append(_centre_of_pressure(model, data))
        ncon.append(data.ncon)
    return np.stack(taus), np.stack(qs), np.stack(points), np.array(ncon)


@dataclass
class LocalisationDataset(NoisyReadings):
    """``N`` localisation problems (float64 tensors).

    Attributes:
        xi: (N, 3) true post offsets.
        gamma: (N, k, 7) external joint torques without noise.
        q: (N, k, 7) settled joint angles.
        contact_point: (N, k, 3) MuJoCo's centres of pressure (world), for scoring.
        num_contacts: (N, k) MuJoCo contact counts.
    """

    spec: PostSpec
    xi: torch.Tensor
    gamma: torch.Tensor
    q: torch.Tensor
    contact_point: torch.Tensor
    num_contacts: torch.Tensor


def post_prior(dtype=torch.float64):
    """``(prior, bounds)``: uniform over +-5 cm and +-30 deg; bounds 1.5 times wider."""
    from ..estimation import uniform_prior

    lim = torch.tensor([MAX_SHIFT, MAX_SHIFT, math.radians(MAX_YAW_DEG)], dtype=dtype)
    return uniform_prior(-lim, lim), (-1.5 * lim, 1.5 * lim)


def generate_localisation_datasets(spec: PostSpec, n: int, num_contacts: int = 3, *,
                                   seed: int = 0, progress: bool = False):
    """``n`` problems with offsets uniform in the prior (their own stream, ``seed``)."""
    gen = torch.Generator().manual_seed(4099 + seed)
    prior, _ = post_prior()
    xi = prior((n,), gen)
    chain = panda_chain()
    it = range(n)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="MuJoCo Panda contact localisation", leave=False)
    out = [simulate_contacts(spec, xi[i].numpy(), num_contacts, chain=chain) for i in it]
    tau, q, pts, k = (torch.as_tensor(np.stack(a)) for a in zip(*out))
    return LocalisationDataset(spec, xi, tau, q, pts, k)


def localisation_model(spec: PostSpec, *, p: float = 60.0, k1: float = 1e3, k2: float = 3e2,
                       smoothing: float = 1e-3, reading_scale: float = 1.0, terms=(),
                       dtype=torch.float64):
    """The :class:`~torchgpe.estimation.ContactModel` of the post (the uncertain "object")
    against the hand's hull (the "environment", :func:`hand_geometry`, in the gripper
    frame), the post a smooth body fitted to the sharp box
    (:meth:`SupportGeometry.fit_polytope`), read by the joint
    torques (:class:`~torchgpe.estimation.LinkContactJointTorqueSensor`; per-step data
    ``q``). ``reading_scale`` as in :func:`torchgpe.datasets.panda.panda_models`."""
    from ..estimation import ContactModel, LinkContactJointTorqueSensor
    from ..geometry import SupportGeometry

    post = SupportGeometry.fit_polytope(torch.as_tensor(spec.vertices(), dtype=dtype), p)
    hand = hand_geometry(dtype)
    hand_pose = torch.tensor(HAND_CENTRE + (1.0, 0.0, 0.0, 0.0), dtype=dtype)
    return ContactModel(post, hand, spec.parameterization(dtype),
                        LinkContactJointTorqueSensor(panda_chain(dtype), "tool"),
                        friction=spec.friction, k1=k1, k2=k2, smoothing=smoothing,
                        reading_scale=None if reading_scale == 1.0 else reading_scale,
                        environment_pose=hand_pose, terms=list(terms), horizon=float("inf"))


def hand_surface(num_points: int = 4000, dtype=torch.float64):
    """``(points (M, 3), outward normals (M, 3))`` on the hand's hull in the gripper frame:
    support points of ``M`` nearly uniform directions, which are their normals (the
    contact particle filter's candidates)."""
    from ..geometry import fibonacci_sphere

    d = fibonacci_sphere(num_points, dtype=dtype)
    with torch.no_grad():
        pts = hand_geometry(dtype).support_point(d)
    return pts + torch.tensor(HAND_CENTRE, dtype=dtype), d
