"""Peg-in-hole touch data from MuJoCo, the independent simulator (paper Sec. V-A).

A peg (rectangular prism, 8 vertices, or hexagonal prism, 12 vertices) is held in a
parallel gripper at an unknown grasp offset ``xi = (dx, dz, theta)``: a translation in the
finger plane (gripper x-z) and a rotation about the finger-closing axis (gripper y), see
:class:`torchgpe.estimation.PlanarGraspOffset`. The hole is a block whose opening is
``clearance`` larger than the peg on every side, built from 4 (rectangular) or 6
(hexagonal) convex wall pieces.

MuJoCo simulates the *sharp* geometry. The gripper has a free joint welded (soft
equality) to a mocap target; the peg is a rigid child body of the gripper, and a
force/torque sensor sits at a site on the peg body at the wrist (the gripper origin, in
gripper axes), so it reads the wrench between peg and gripper (MuJoCo's sign, the one of
:func:`torchgpe.forces.wrench_map`). Gravity is off.

Each touch is a guarded move, as a position-controlled arm would make it: the mocap target
descends (or moves sideways) from a commanded approach pose until the sensed force passes
a threshold, then holds and the scene settles quasi-statically. The estimator gets the
sensor readings and the settled gripper poses (what the arm's encoders report), never the
grasp offset. Requires ``mujoco`` (the ``experiments`` extra).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .._optional import require
from ..estimation.parameterization import PlanarGraspOffset
from ..geometry.pose import axis_angle_to_quaternion, pose_compose, quaternion_to_matrix
from .._validation import check_int
from .generation import chunks, default_chunk, map_tasks

__all__ = ["PegInHoleSpec", "rect_peg", "hex_peg", "Touch", "PegDataset", "generate_datasets",
           "simulate_touches", "scene_xml", "sample_offsets", "nominal_model", "offset_prior",
           "peg_world_pose", "hole_pose", "perturbed_peg", "start_pose"]

WRIST_TO_PEG = 0.06  # nominal peg centre below the wrist (gripper origin), metres


@dataclass(frozen=True)
class Touch:
    """A guarded move: tilt the gripper, place the peg tip, move along ``direction``.

    Attributes:
        tilt: (3,) axis-angle of the gripper in the world (radians).
        tip: (3,) world position where the nominal peg's lowest point starts the move.
        direction: (3,) unit direction of the move.
    """

    tilt: tuple[float, float, float]
    tip: tuple[float, float, float]
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)


@dataclass
class PegInHoleSpec:
    """Sharp peg and hole geometry (metres) and the touch protocol.

    Attributes:
        name: ``"rect"`` or ``"hex"``.
        peg_vertices: (n, 3) peg vertices about the peg centre.
        hole_pieces: list of (k, 3) convex wall pieces (world), the hole's top at z = 0.
        touches: the three guarded moves.
        friction: Coulomb friction of every MuJoCo geom (also the estimator's ``mu``).
        nominal: (7,) nominal peg pose in the gripper frame.
        planning_vertices: the vertices the robot plans its approach poses with (None: the
            peg's own). A peg that differs from its CAD model (:func:`perturbed_peg`) is
            approached as the nominal one would be.
    """

    name: str
    peg_vertices: np.ndarray
    hole_pieces: list[np.ndarray]
    touches: list[Touch]
    friction: float = 0.5
    nominal: np.ndarray = field(default_factory=lambda: np.array(
        [0.0, 0.0, -WRIST_TO_PEG, 1.0, 0.0, 0.0, 0.0]))
    planning_vertices: np.ndarray | None = None
    max_travel: float = 0.02

    def parameterization(self, dtype=torch.float64) -> PlanarGraspOffset:
        return PlanarGraspOffset(torch.tensor(self.nominal, dtype=dtype), closing_axis=1)


def _prism_ring(sides: int, radius: float, angle0: float = 0.0) -> np.ndarray:
    ang = angle0 + np.arange(sides) * 2 * np.pi / sides
    return np.stack((radius * np.cos(ang), radius * np.sin(ang)), -1)


def _extrude(ring: np.ndarray, z0: float, z1: float) -> np.ndarray:
    k = len(ring)
    return np.concatenate((np.c_[ring, np.full(k, z1)], np.c_[ring, np.full(k, z0)]))


def _box(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], dtype=float)


def _touches(reach_x: float, reach_y: float, tilt_deg: float) -> list[Touch]:
    t = math.radians(tilt_deg)
    return [
        # tilted about the closing axis, the low edge lands on the +x wall's top
        Touch(tilt=(0.0, t, 0.0), tip=(reach_x, 0.0, 0.008)),
        # the other way round, on the -x wall
        Touch(tilt=(0.0, -t, 0.0), tip=(-reach_x, 0.0, 0.008)),
        # tilted about x and y, one corner lands on the +y wall (a tilt about x alone
        # puts an edge parallel to x down, which any grasp rotation tips onto a corner)
        Touch(tilt=(-t, 0.6 * t, 0.0), tip=(0.0, reach_y, 0.008)),
    ]


def rect_peg(clearance: float = 1e-3, half_extents=(0.02, 0.015, 0.05), outer: float = 0.06,
             depth: float = 0.04, tilt_deg: float = 10.0) -> PegInHoleSpec:
    """Rectangular peg (8 vertices) and a hole of 4 box-shaped wall pieces."""
    a, b, h = half_extents
    peg = _box((-a, -b, -h), (a, b, h))
    ha, hb = a + clearance, b + clearance
    pieces = [
        _box((ha, -outer, -depth), (outer, outer, 0.0)),
        _box((-outer, -outer, -depth), (-ha, outer, 0.0)),
        _box((-ha, hb, -depth), (ha, outer, 0.0)),
        _box((-ha, -outer, -depth), (ha, -hb, 0.0)),
    ]
    return PegInHoleSpec("rect", peg, pieces, _touches(ha + 0.008, hb + 0.008, tilt_deg))


def _offset_polygon(ring: np.ndarray, d: float) -> np.ndarray:
    """The convex counter-clockwise polygon ``ring`` (k, 2) with every edge moved ``d``
    outwards (its vertices: the intersections of consecutive moved edges)."""
    edge = np.roll(ring, -1, 0) - ring
    normal = np.stack((edge[:, 1], -edge[:, 0]), -1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = (normal * ring).sum(1) + d  # edge k: normal_k . x = offset_k
    out = []
    for k in range(len(ring)):
        A = np.stack((normal[k - 1], normal[k]))
        out.append(np.linalg.solve(A, np.array([offset[k - 1], offset[k]])))
    return np.array(out)


def hex_peg(clearance: float = 1e-3, radius: float = 0.02, half_height: float = 0.05,
            outer: float = 0.07, depth: float = 0.04, tilt_deg: float = 10.0,
            scale_xy=(1.0, 1.0)) -> PegInHoleSpec:
    """Hexagonal peg (12 vertices) and a hole of 6 trapezoidal wall pieces.

    ``scale_xy`` stretches the hexagon along x and y (an irregular hexagon); the hole's
    opening is then the stretched hexagon grown by ``clearance`` on every side.
    """
    sx, sy = (float(v) for v in scale_xy)
    ring = _prism_ring(6, radius) * np.array([sx, sy])
    peg = _extrude(ring, -half_height, half_height)
    inradius = radius * math.cos(math.pi / 6) + clearance
    if (sx, sy) == (1.0, 1.0):
        inner = _prism_ring(6, inradius / math.cos(math.pi / 6))
        reach_x = radius + clearance
    else:
        inner = _offset_polygon(ring, clearance)
        inradius = float(inner[:, 1].max())
        reach_x = float(inner[:, 0].max())
    outer_ring = _prism_ring(6, outer)
    pieces = []
    for k in range(6):
        quad = np.stack((inner[k], inner[(k + 1) % 6], outer_ring[(k + 1) % 6], outer_ring[k]))
        pieces.append(_extrude(quad, -depth, 0.0))
    # the peg's corner points along +x, its flat side faces +y
    return PegInHoleSpec("hex", peg, pieces,
                         _touches(reach_x + 0.008, inradius + 0.008, tilt_deg))


def perturbed_peg(spec: PegInHoleSpec, scale, clearance: float, *,
                  raise_approach: float = 0.005) -> PegInHoleSpec:
    """The true peg and hole of a scene whose peg differs from its nominal model ``spec``
    (built by :func:`rect_peg` or :func:`hex_peg`): the peg scaled by
    ``scale`` (3,) along its axes, the hole's opening ``clearance`` wider than it on every
    side. The touches are the nominal ones, planned with the nominal vertices
    (``planning_vertices``), and start ``raise_approach`` (m) higher, so that a longer
    peg still starts clear of the walls; the guarded moves may run 3 cm (a shorter peg
    travels further)."""
    import dataclasses

    sx, sy, sz = (float(v) for v in scale)
    if not all(0.5 <= v <= 1.5 for v in (sx, sy, sz)):
        raise ValueError(f"scale must be 3 numbers in [0.5, 1.5], got {list(scale)}")
    if not (clearance > 0 and math.isfinite(clearance)):
        raise ValueError(f"clearance must be finite and > 0, got {clearance}")
    extent = np.abs(spec.peg_vertices).max(0)  # half-extents; the hexagon's circumradius
    if spec.name == "rect":
        true = rect_peg(clearance, half_extents=(extent[0] * sx, extent[1] * sy,
                                                 extent[2] * sz))
    elif spec.name == "hex":
        true = hex_peg(clearance, radius=float(extent[0]), half_height=extent[2] * sz,
                       scale_xy=(sx, sy))
    else:
        raise ValueError(f"spec.name must be 'rect' or 'hex', got {spec.name!r}")
    touches = [dataclasses.replace(t, tip=(t.tip[0], t.tip[1], t.tip[2] + raise_approach))
               for t in spec.touches]
    return dataclasses.replace(true, touches=touches, friction=spec.friction,
                               nominal=spec.nominal.copy(), max_travel=0.03,
                               planning_vertices=spec.peg_vertices.copy())


# ---------------------------------------------------------------------------- MuJoCo scene
def _mesh_xml(name: str, verts: np.ndarray) -> str:
    return f'<mesh name="{name}" vertex="{" ".join(f"{v:.9g}" for v in verts.ravel())}"/>'


def _quat_str(q) -> str:
    return " ".join(f"{v:.12g}" for v in q)


def peg_and_hole_xml(spec: PegInHoleSpec):
    """``(assets, walls, contact)``: the MJCF meshes of the peg and the hole pieces, the
    hole's wall geoms, and the contact attributes (stiff, nearly rigid) every geom of the
    peg scenes takes."""
    contact = f'friction="{spec.friction} 0.005 0.0001" solref="0.004 1"'
    assets = [_mesh_xml("peg", spec.peg_vertices)]
    assets += [_mesh_xml(f"hole{k}", v) for k, v in enumerate(spec.hole_pieces)]
    walls = "\n".join(f'<geom name="hole{k}" type="mesh" mesh="hole{k}" {contact}/>'
                      for k in range(len(spec.hole_pieces)))
    return "".join(assets), walls, contact


def held_object_scene_xml(name: str, timestep: float, assets: str, world: str,
                          held: str) -> str:
    """MJCF of the scenes where a gripper holds an object: ``world`` (the static geoms),
    the gripper as a free body welded (soft equality) to a mocap target, ``held`` (its
    child bodies: the object, and the site ``ft`` that the force/torque sensor reads),
    gravity off, stiff elliptic-cone contacts."""
    return f"""
<mujoco model="{name}">
  <option gravity="0 0 0" timestep="{timestep}" cone="elliptic" impratio="10"/>
  <asset>{assets}</asset>
  <worldbody>
    {world}
    <body name="target" mocap="true"/>
    <body name="gripper">
      <freejoint/>
      <inertial pos="0 0 0" mass="5.0" diaginertia="1 1 1"/>
      {held}
    </body>
  </worldbody>
  <equality><weld body1="gripper" body2="target" solref="0.02 1"/></equality>
  <sensor><force site="ft"/><torque site="ft"/></sensor>
</mujoco>"""


def scene_xml(spec: PegInHoleSpec, grasp_offset: np.ndarray, timestep: float = 0.001) -> str:
    """MJCF of the scene with the peg held at ``grasp_offset`` (7,) in the gripper frame."""
    assets, walls, contact = peg_and_hole_xml(spec)
    inv = _invert(grasp_offset)
    peg = (f'<body name="peg" pos="{_quat_str(grasp_offset[:3])}" '
           f'quat="{_quat_str(grasp_offset[3:])}">'
           f'<geom name="peg" type="mesh" mesh="peg" mass="0.1" {contact}/>'
           f'<site name="ft" pos="{_quat_str(inv[:3])}" quat="{_quat_str(inv[3:])}"/></body>')
    return held_object_scene_xml(f"peg_in_hole_{spec.name}", timestep, assets, walls, peg)


def _invert(pose: np.ndarray) -> np.ndarray:
    w, x, y, z = pose[3:]
    qc = np.array([w, -x, -y, -z])
    return np.concatenate((-_rotation(qc) @ pose[:3], qc))


def _rotation(q) -> np.ndarray:
    return quaternion_to_matrix(torch.as_tensor(np.asarray(q, dtype=float))).numpy()


def _approach_pose(spec: PegInHoleSpec, touch: Touch) -> np.ndarray:
    """Gripper pose that puts the *nominal* peg's lowest point at ``touch.tip``."""
    q = axis_angle_to_quaternion(torch.tensor(touch.tilt, dtype=torch.float64)).numpy()
    R = _rotation(q)
    Rn = _rotation(spec.nominal[3:])
    verts = spec.peg_vertices if spec.planning_vertices is None else spec.planning_vertices
    pts = (R @ (Rn @ verts.T + spec.nominal[:3, None])).T  # gripper origin at 0
    centre_low = pts[np.abs(pts[:, 2] - pts[:, 2].min()) < 1e-6].mean(0)  # lowest edge/face
    return np.concatenate((np.asarray(touch.tip) - centre_low, q))


def start_pose(spec: PegInHoleSpec, touch: Touch) -> np.ndarray:
    """(7,) the gripper pose where :func:`simulate_touches` starts ``touch`` (the nominal
    peg's lowest point at ``touch.tip``)."""
    return _approach_pose(spec, touch)


def guarded_move(model, data, direction, speed: float, threshold: float, max_travel: float,
                 touch, travelled: float = 0.0) -> float:
    """Move the mocap target along ``direction`` at ``speed`` until the sensed force passes
    ``threshold``; returns the distance travelled so far (``RuntimeError`` past
    ``max_travel``)."""
    mujoco = require("mujoco", "simulating touches")

    dt = model.opt.timestep
    while np.linalg.norm(data.sensordata[:3]) < threshold:
        if travelled > max_travel:
            raise RuntimeError(f"touch {touch} made no contact within {max_travel} m")
        data.mocap_pos[0] = data.mocap_pos[0] + speed * dt * direction
        travelled += speed * dt
        mujoco.mj_step(model, data)
    return travelled


def settle(model, data, seconds: float):
    """Run ``seconds`` with the target held; returns the reading (6,) and the gripper pose
    (7,), its quaternion normalised."""
    mujoco = require("mujoco", "simulating touches")

    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    q = data.qpos[3:7] / np.linalg.norm(data.qpos[3:7])
    return data.sensordata[:6].copy(), np.concatenate((data.qpos[:3], q))


def simulate_touches(spec: PegInHoleSpec, xi: np.ndarray, *, force_threshold: float = 20.0,
                     speed: float = 0.002, settle_s: float = 0.5,
                     max_travel: float | None = None, parameterization=None, touches=None):
    """Guarded touches (default: the spec's three) with the peg held at grasp offset ``xi``
    of ``parameterization`` (default: the spec's planar offset, ``xi`` (3,); a
    :class:`~torchgpe.PoseOffset` for others, e.g. ``PoseOffset.full``, ``xi`` (6,)).

    Returns ``(gamma (T, 6), gripper_poses (T, 7), commanded (T, 7), num_contacts (T,))``:
    the settled force/torque readings, the settled gripper poses, the commanded (held)
    mocap poses, and MuJoCo's contact counts. ``max_travel`` defaults to the spec's.
    """
    mujoco = require("mujoco", "simulating touches")

    max_travel = spec.max_travel if max_travel is None else max_travel
    param = spec.parameterization() if parameterization is None else parameterization
    with torch.no_grad():
        offset = param(torch.as_tensor(xi, dtype=torch.float64)).numpy()
    model = mujoco.MjModel.from_xml_string(scene_xml(spec, offset))
    gammas, poses, commanded, ncon = [], [], [], []
    for touch in spec.touches if touches is None else touches:
        data = mujoco.MjData(model)
        start = _approach_pose(spec, touch)
        data.qpos[:7] = start
        data.mocap_pos[0], data.mocap_quat[0] = start[:3], start[3:]
        mujoco.mj_forward(model, data)
        d = np.asarray(touch.direction, dtype=float)
        guarded_move(model, data, d, speed, force_threshold, max_travel, touch)
        gamma, pose = settle(model, data, settle_s)
        gammas.append(gamma)
        poses.append(pose)
        commanded.append(np.concatenate((data.mocap_pos[0], data.mocap_quat[0])))
        ncon.append(data.ncon)
    return np.stack(gammas), np.stack(poses), np.stack(commanded), np.array(ncon)


class NoisyReadings:
    """``noisy_gamma`` for a dataset with noise-free readings ``gamma (N, T, n)``."""

    def noisy_gamma(self, std, generator: torch.Generator) -> torch.Tensor:
        """(N, T, n) readings with i.i.d. Gaussian noise, ``std`` a float or per channel."""
        std = torch.as_tensor(std, dtype=self.gamma.dtype)
        noise = torch.randn(self.gamma.shape, generator=generator, dtype=self.gamma.dtype)
        return self.gamma + std * noise


@dataclass
class PegDataset(NoisyReadings):
    """``N`` datasets of one peg: truths and noise-free readings (float64 tensors).

    Attributes:
        xi: (N, 3) true grasp offsets.
        gamma: (N, T, 6) readings without noise.
        gripper_poses: (N, T, 7) settled gripper poses.
        commanded: (N, T, 7) commanded (mocap) poses.
        num_contacts: (N, T) MuJoCo contact counts.
        index: (N,) which of the drawn offsets each dataset is (``generate_datasets``'
            ``on_failure="skip"`` may drop some); None where unknown.
    """

    spec: PegInHoleSpec
    xi: torch.Tensor
    gamma: torch.Tensor
    gripper_poses: torch.Tensor
    commanded: torch.Tensor
    num_contacts: torch.Tensor
    index: torch.Tensor | None = None


MAX_SHIFT, MAX_ANGLE_DEG = 3e-3, 3.0  # support of the true grasp offsets


def _offset_limits(max_shift: float, max_angle_deg: float, dtype=torch.float64):
    return torch.tensor([max_shift, max_shift, math.radians(max_angle_deg)], dtype=dtype)


def sample_offsets(n: int, generator: torch.Generator, *, max_shift: float = MAX_SHIFT,
                   max_angle_deg: float = MAX_ANGLE_DEG) -> torch.Tensor:
    """(n, 3) grasp offsets uniform in ``±max_shift`` (m) and ``±max_angle_deg``."""
    lim = _offset_limits(max_shift, max_angle_deg)
    return (2 * torch.rand(n, 3, generator=generator, dtype=torch.float64) - 1) * lim


def _simulate_one(spec: PegInHoleSpec, xi: np.ndarray):
    """``simulate_touches``' output, or the reason it failed (a string)."""
    try:
        out = simulate_touches(spec, xi)
    except RuntimeError as err:  # a guarded move that found no contact
        return str(err)
    if not all(np.isfinite(a).all() for a in out):
        return "the simulation returned non-finite readings or poses"
    return out


def _simulate_chunk(spec: PegInHoleSpec, xi: np.ndarray) -> list:
    return [_simulate_one(spec, x) for x in xi]


def generate_datasets(spec: PegInHoleSpec, n: int = 10, *, seed: int = 0,
                      progress: bool = False, executor=None, max_workers: int | None = None,
                      chunk_size: int | None = None, on_failure: str = "raise") -> PegDataset:
    """Simulate ``n`` datasets with random grasp offsets (see :func:`sample_offsets`).

    The offsets come from their own random stream (``seed`` offset by 7919), so that an
    estimator seeded with the same ``seed`` never draws the truth as a start. They are
    drawn here, before any simulation, so the datasets are bitwise the same whichever
    ``executor`` runs them.

    Args:
        executor: ``"serial"``, ``"process"`` (a local process pool), ``"ray"`` (Ray
            tasks) or a ``concurrent.futures.Executor``; see
            :func:`torchgpe.datasets.generation.map_tasks`. None: ``"process"`` for 16
            datasets or more, else ``"serial"`` (a pool's start, about 1-2 s, would
            dominate).
        max_workers: the process pool's size (default: every core).
        chunk_size: datasets per task (default: about four tasks per worker, at most 64).
        on_failure: what a dataset whose simulation fails (a touch that finds no contact,
            non-finite readings) does. ``"raise"``: a ``RuntimeError`` that names the
            first failed dataset and its offset, after every task has run. ``"skip"``:
            the others are kept, with a warning; ``PegDataset.index`` says which of the
            ``n`` drawn offsets they are.
    """
    check_int("n", n, 1)
    if on_failure not in ("raise", "skip"):
        raise ValueError(f"on_failure must be 'raise' or 'skip', got {on_failure!r}")
    gen = torch.Generator().manual_seed(7919 + seed)
    xi = sample_offsets(n, gen)
    if executor is None:
        executor = "process" if n >= 16 else "serial"
    workers = max_workers or os.cpu_count() or 1
    if chunk_size is None:
        chunk_size = 1 if executor == "serial" else default_chunk(n, workers)
    check_int("chunk_size", chunk_size, 1)
    parts = chunks(n, chunk_size)
    out = map_tasks(_simulate_chunk, [(spec, xi[r].numpy()) for r in parts],
                    executor=executor, max_workers=max_workers, progress=progress,
                    desc=f"MuJoCo {spec.name} touches", weights=[len(r) for r in parts])
    out = [d for part in out for d in part]
    failed = [i for i, d in enumerate(out) if isinstance(d, str)]
    if failed and (on_failure == "raise" or len(failed) == n):
        i = failed[0]
        raise RuntimeError(
            f"{len(failed)} of {n} simulated datasets failed; the first, dataset {i} (grasp "
            f"offset {xi[i].tolist()}): {out[i]}"
            + ("" if len(failed) == n else "; on_failure='skip' keeps the others"))
    if failed:
        warnings.warn(f"generate_datasets: skipped {len(failed)} of {n} datasets whose "
                      f"simulation failed (indices {failed[:10]}{'...' if len(failed) > 10 else ''})",
                      RuntimeWarning, stacklevel=2)
    dropped = set(failed)
    index = torch.tensor([i for i in range(n) if i not in dropped], dtype=torch.int64)
    g, p, c, k = (torch.as_tensor(np.stack(a)) for a in zip(*[out[i] for i in index.tolist()]))
    return PegDataset(spec, xi[index], g, p, c, k, index)


def hole_pose(dtype=torch.float64) -> torch.Tensor:
    """The hole's pose (identity: its pieces are given in world coordinates)."""
    return torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=dtype)


def peg_world_pose(spec: PegInHoleSpec, xi: torch.Tensor, gripper_pose: torch.Tensor):
    """(..., 7) world pose of the peg held at ``xi`` by a gripper at ``gripper_pose``."""
    return pose_compose(gripper_pose, spec.parameterization(xi.dtype)(xi))


# ---------------------------------------------------------------------------- estimation set-up
def nominal_model(spec: PegInHoleSpec, *, p: float = 150.0, k1: float = 1e3, k2: float = 3e2,
                  smoothing: float = 1e-3, dtype=torch.float64, learnable: bool = False,
                  covariance=None):
    """The estimator's :class:`~torchgpe.estimation.ContactModel` from the *nominal* geometry.

    The peg and every hole piece are smooth bodies fitted to the sharp polytopes
    (:meth:`SupportGeometry.fit_polytope`, exponent ``p``), which is all the estimator
    knows of the geometry MuJoCo simulated. ``k1``, ``k2`` and ``smoothing`` are those of
    :class:`~torchgpe.estimation.ContactModel` (as is ``covariance``, of one reading).
    """
    from ..estimation import ContactModel, WristForceTorqueSensor
    from ..geometry import SupportCompound, SupportGeometry

    peg = SupportGeometry.fit_polytope(torch.as_tensor(spec.peg_vertices, dtype=dtype), p,
                                       learnable=learnable)
    hole = SupportCompound([SupportGeometry.fit_polytope(torch.as_tensor(v, dtype=dtype), p)
                            for v in spec.hole_pieces])
    return ContactModel(peg, hole, spec.parameterization(dtype), WristForceTorqueSensor(),
                        friction=spec.friction, k1=k1, k2=k2, smoothing=smoothing,
                        covariance=covariance, environment_pose=hole_pose(dtype),
                        horizon=float("inf"))


def offset_prior(dtype=torch.float64, *, max_shift: float = MAX_SHIFT,
                 max_angle_deg: float = MAX_ANGLE_DEG, bounds_factor: float = 1.0):
    """``(prior, bounds)`` for a planar grasp offset ``(t_a, t_b, theta)``.

    The prior is uniform over ``±max_shift`` (m) and ``±max_angle_deg`` (default: the
    datasets' support, 3 mm and 3 deg); the bounds, for the estimators' ``bounds``, are
    ``bounds_factor`` times wider (default 1: the prior's support, the experiments' value;
    see :func:`torchgpe.estimation.offset_prior`).
    """
    from ..estimation import offset_prior as prior_and_bounds

    for name, v in (("max_shift", max_shift), ("max_angle_deg", max_angle_deg),
                    ("bounds_factor", bounds_factor)):
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{name} must be finite and > 0, got {v}")
    prior, (low, high) = prior_and_bounds(_offset_limits(max_shift, max_angle_deg),
                                          bounds_factor=bounds_factor)
    return prior, (low.to(dtype), high.to(dtype))


def hole_mesh(spec: PegInHoleSpec):
    """The hole block as one watertight ``trimesh.Trimesh`` (the union of its pieces).

    The input for an automatic decomposition
    (:meth:`SupportCompound.from_mesh_decomposition`), as for an arbitrary CAD part.
    """
    import trimesh

    tops = [pc[np.isclose(pc[:, 2], pc[:, 2].max())] for pc in spec.hole_pieces]
    z_top = max(float(pc[:, 2].max()) for pc in spec.hole_pieces)
    z_bot = min(float(pc[:, 2].min()) for pc in spec.hole_pieces)
    pts = np.concatenate([t[:, :2] for t in tops])
    # the opening is the hole's inner polygon: the peg-facing corners of the pieces
    r = np.linalg.norm(pts, axis=1)
    inner = np.unique(np.round(pts[r < r.min() * 1.5 + 1e-9], 12), axis=0)
    outer = np.unique(np.round(pts[r > r.max() * 0.8], 12), axis=0)

    def ring(q):
        return q[np.argsort(np.arctan2(q[:, 1], q[:, 0]))]

    inner, outer = ring(inner), ring(outer)
    if len(inner) != len(outer):
        raise ValueError("hole_mesh needs as many outer as inner corners")
    k = len(inner)
    v = np.concatenate([np.c_[outer, np.full(k, z_top)], np.c_[inner, np.full(k, z_top)],
                        np.c_[outer, np.full(k, z_bot)], np.c_[inner, np.full(k, z_bot)]])
    to, ti, bo, bi = 0, k, 2 * k, 3 * k  # top/bottom, outer/inner rings
    faces = []
    for a in range(k):
        b = (a + 1) % k
        faces += [[to + a, to + b, ti + b], [to + a, ti + b, ti + a]]  # top annulus
        faces += [[bo + a, bi + b, bo + b], [bo + a, bi + a, bi + b]]  # bottom annulus
        faces += [[to + a, bo + a, bo + b], [to + a, bo + b, to + b]]  # outer wall
        faces += [[ti + a, ti + b, bi + b], [ti + a, bi + b, bi + a]]  # inner wall
    mesh = trimesh.Trimesh(v, np.array(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh
