"""Dish placing (paper Sec. V-B) in MuJoCo: mesh dishes, floor touches, a narrow rack.

A dish is held by its rim between the two fingers of a parallel gripper, at an unknown
grasp offset ``xi = (dx, dz, theta)`` in the gripper's closing plane
(:class:`torchgpe.estimation.PlanarGraspOffset`, closing axis y). The fingers press on
the rim's two faces, so the closing axis is the rim's surface normal: it is tilted from
the dish's own axis by the rim's slope, which is what makes a turn about it tilt the dish.
The robot touches the floor with the dish's edge ``k`` times at different gripper tilts
(guarded moves, a wrist force/torque sensor), estimates ``xi`` and then stands the dish in
one slot of a narrow rack, with the gripper pose computed from the estimate.

Geometry. The dishes are revolved profiles built with trimesh (no downloads):
:func:`dinner_plate`, :func:`deep_plate` and :func:`saucer`; :func:`dish_from_mesh` takes
a user's own mesh (a ``trimesh.Trimesh`` or a file) instead. Every dish is expressed in its
*grasp frame*, whose origin is the grasp point on the rim and whose axes are the gripper's
at the nominal grasp. MuJoCo collides the dish by its CoACD convex pieces; the estimator
sees only floor contacts, and a floor touches a body only through the body's convex hull,
so its model is the smoothed hull (:meth:`SupportGeometry.from_mesh`, at most 64 vertices,
with its ``support_bounds``). The rack never enters the estimator: it is only simulated.

Simulation. The touches run as in :mod:`torchgpe.datasets.peg_in_hole` (gravity off, the
dish a rigid child of a free gripper welded to a mocap target, the sensor at the wrist).
The placement runs in a second scene with gravity on, where the dish is a free body welded
to the gripper by an equality that is switched off at release. :func:`placement_success`
is the success test, in code. Requires ``mujoco`` (the ``experiments`` extra).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .._optional import require
from ..estimation.parameterization import PlanarGraspOffset
from ..geometry.pose import axis_angle_to_quaternion, pose_compose
from .peg_in_hole import (NoisyReadings, Touch, _invert, _mesh_xml, _quat_str, _rotation,
                          guarded_move, held_object_scene_xml, settle)
from .peg_in_hole import sample_offsets as _planar_offsets

__all__ = ["DishSpec", "RackSpec", "DishDataset", "PlacementOutcome", "dinner_plate",
           "deep_plate", "saucer", "dish_from_mesh", "revolve_profile", "simulate_touches",
           "generate_grasps", "nominal_model", "offset_prior", "placement_pose",
           "simulate_placement", "placement_success", "rack_for", "start_pose"]

#: the support error the dishes' 64-vertex hulls at p = 300 are held to (they reach 0.6%)
DISH_TOLERANCE = 0.01
FINGER_LENGTH = 0.05  # grasp point below the wrist (gripper origin), metres
MAX_SHIFT, MAX_ANGLE_DEG = 0.015, 10.0  # support of the true grasp offsets


# ---------------------------------------------------------------------------- geometry
def _check_simple_polygon(prof: np.ndarray) -> None:
    """``ValueError`` for a closed polygon that has no area (collinear points) or whose
    edges cross (a bow tie): its revolution would not be a solid."""
    r, z = prof[:, 0], prof[:, 1]
    area = 0.5 * float(np.dot(r, np.roll(z, -1)) - np.dot(z, np.roll(r, -1)))
    size = float(np.ptp(prof, axis=0).max())
    if not abs(area) > 1e-12 * size * size:
        raise ValueError("profile encloses no area (its points are collinear)")
    k = len(prof)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    for i in range(k):
        a, b = prof[i], prof[(i + 1) % k]
        for j in range(i + 2, k):
            if (j + 1) % k == i:
                continue  # adjacent edges share a point
            c, d = prof[j], prof[(j + 1) % k]
            if (cross(a, b, c) * cross(a, b, d) < 0) and (cross(c, d, a) * cross(c, d, b) < 0):
                raise ValueError(f"profile edges {i} and {j} cross (a self-intersecting "
                                 "polygon)")


def revolve_profile(profile, sections: int = 32):
    """A watertight ``trimesh.Trimesh`` of the closed (r, z) profile revolved about z.

    ``profile`` is a (k, 2) polygon in the r-z half plane (r >= 0), counter-clockwise, not
    closed (the last point connects to the first); points on the axis (r = 0) are shared.
    """
    import trimesh

    from .._validation import check_int

    sections = check_int("sections", sections, 3)
    try:
        prof = np.asarray(profile, dtype=float)
    except (TypeError, ValueError):
        raise TypeError("profile must be a (k, 2) array of (r, z) points") from None
    if prof.ndim != 2 or prof.shape[1] != 2 or len(prof) < 3:
        raise ValueError(f"profile must be a (k >= 3, 2) array of (r, z) points, got shape "
                         f"{prof.shape}")
    if not np.isfinite(prof).all() or (prof[:, 0] < 0).any():
        raise ValueError("profile points must be finite, with r >= 0")
    if not (prof[:, 0] > 0).any():
        raise ValueError("profile: every point is on the axis (r = 0); nothing to revolve")
    _check_simple_polygon(prof)
    ang = np.arange(sections) * 2 * np.pi / sections
    verts, index = [], {}
    for i, (r, z) in enumerate(prof):
        if r == 0:
            index[i] = [len(verts)] * sections
            verts.append((0.0, 0.0, z))
        else:
            index[i] = list(range(len(verts), len(verts) + sections))
            verts += [(r * math.cos(a), r * math.sin(a), z) for a in ang]
    faces = []
    k = len(prof)
    for i in range(k):
        a, b = index[i], index[(i + 1) % k]
        for s in range(sections):
            t = (s + 1) % sections
            quad = (a[s], b[s], b[t], a[t])
            for tri in ((quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])):
                if len(set(tri)) == 3:
                    faces.append(tri)
    mesh = trimesh.Trimesh(np.array(verts), np.array(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_watertight:
        raise ValueError("the revolved profile is not watertight (self-intersecting profile?)")
    return mesh


@dataclass
class DishSpec:
    """A dish in its grasp frame, and how it is touched on the floor.

    Attributes:
        name: a label.
        mesh: the dish (``trimesh.Trimesh``) in the grasp frame (metres).
        radius: the rim's outer radius.
        depth: the dish's overall thickness along its axis (what a rack slot must fit).
        axis: (3,) the dish's axis in the grasp frame (unit).
        center: (3,) the dish's axis point at the bottom (the foot's plane), grasp frame.
        touches: the guarded floor touches.
        friction: Coulomb friction of every MuJoCo geom (also the estimator's ``mu``).
        mass: kilograms (the placement scene has gravity).
        dish_frame: (7,) pose of the dish frame (axis z, foot on z = 0, grasp point on +x)
            in the grasp frame.
        nominal: (7,) nominal pose of the grasp frame in the gripper frame.
    """

    name: str
    mesh: object
    radius: float
    depth: float
    axis: np.ndarray
    center: np.ndarray
    touches: list[Touch]
    dish_frame: np.ndarray
    friction: float = 0.5
    mass: float = 0.5
    nominal: np.ndarray = field(default_factory=lambda: np.array(
        [0.0, 0.0, -FINGER_LENGTH, 1.0, 0.0, 0.0, 0.0]))

    def parameterization(self, dtype=torch.float64) -> PlanarGraspOffset:
        return PlanarGraspOffset(torch.tensor(self.nominal, dtype=dtype), closing_axis=1)


def _grasp_frame(mesh, grasp_radius: float):
    """(R, t): the grasp frame in the dish frame (dish axis z, foot at z = 0): origin on
    the rim's mid-surface at radius ``grasp_radius`` on +x, y along the rim's upper
    surface normal (the closing axis), z along the rim outwards (towards the wrist)."""
    import trimesh

    # the dish's section in the x-z plane, and its crossings with the line x = grasp_radius
    segs = trimesh.intersections.mesh_plane(mesh, plane_normal=[0.0, 1.0, 0.0],
                                            plane_origin=[0.0, 0.0, 0.0])
    crossings = []  # (z, slope dz/dx)
    for a, b in segs:
        if (a[0] - grasp_radius) * (b[0] - grasp_radius) <= 0 and a[0] != b[0]:
            u = (grasp_radius - a[0]) / (b[0] - a[0])
            crossings.append((a[2] + u * (b[2] - a[2]), (b[2] - a[2]) / (b[0] - a[0])))
    if len(crossings) < 2:
        raise ValueError(f"the dish has no rim at radius {grasp_radius:g}")
    crossings.sort()
    (z_bot, _), (z_top, slope) = crossings[0], crossings[-1]
    n = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)  # upper surface, upwards
    z = np.array([n[2], 0.0, -n[0]])  # along the rim, outwards
    x = np.cross(n, z)
    origin = np.array([grasp_radius, 0.0, 0.5 * (z_bot + z_top)])
    return np.stack((x, n, z), axis=1), origin


def _check_grasp_frame(grasp_frame, vertices: np.ndarray):
    """``(R, t)`` of a user's (7,) grasp-frame pose in the dish frame, or a ``ValueError``
    (its point must lie within the mesh's bounding box, grown by its size)."""
    from ..geometry.pose import quaternion_to_matrix

    g = np.asarray(grasp_frame, dtype=float).reshape(-1) if not torch.is_tensor(
        grasp_frame) else grasp_frame.detach().double().cpu().numpy().reshape(-1)
    if g.shape != (7,) or not np.isfinite(g).all() or not np.linalg.norm(g[3:]) > 1e-9:
        raise ValueError(f"grasp_frame must be a finite (7,) pose (x, y, z, qw, qx, qy, qz) "
                         f"with a non-zero quaternion, got {np.asarray(grasp_frame).tolist()}")
    lo, hi = vertices.min(0), vertices.max(0)
    if ((g[:3] < lo - (hi - lo)) | (g[:3] > hi + (hi - lo))).any():
        raise ValueError(f"grasp_frame's point {g[:3].tolist()} is far outside the mesh "
                         f"(bounds {lo.tolist()} .. {hi.tolist()}): is it in the mesh's frame "
                         "and units?")
    R = quaternion_to_matrix(torch.as_tensor(g[3:] / np.linalg.norm(g[3:]))).numpy()
    return R, g[:3]


def _as_grasp_frame(mesh, grasp_radius: float):
    """The mesh moved into its grasp frame, with the dish axis, the foot centre and the
    dish frame's pose there."""
    return _in_frame(mesh, _grasp_frame(mesh, grasp_radius))


def _in_frame(mesh, frame):
    """``_as_grasp_frame`` for the grasp frame ``(R, t)`` in the dish frame."""
    R, t = frame
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    out = mesh.copy()
    out.apply_transform(T)
    from trimesh.transformations import quaternion_from_matrix  # (w, x, y, z)

    q = quaternion_from_matrix(T)
    return out, R.T @ np.array([0.0, 0.0, 1.0]), -R.T @ t, np.concatenate((-R.T @ t, q))


def _floor_touches(tilt_deg: float) -> list[Touch]:
    """Four guarded moves straight down: the gripper tilted about its closing axis (the
    dish's low edge rolls round the rim) and about its x axis (the dish's plane tips)."""
    t = math.radians(tilt_deg)
    return [Touch(tilt=(0.0, t, 0.0), tip=(0.0, 0.0, 0.008)),
            Touch(tilt=(0.0, -t, 0.0), tip=(0.0, 0.0, 0.008)),
            Touch(tilt=(0.6 * t, 0.3 * t, 0.0), tip=(0.0, 0.0, 0.008)),
            Touch(tilt=(-0.6 * t, -0.3 * t, 0.0), tip=(0.0, 0.0, 0.008))]


def dish_from_mesh(mesh, name: str = "dish", *, grasp_inset: float = 0.012,
                   grasp_frame=None, tilt_deg: float = 25.0, friction: float = 0.5,
                   mass: float = 0.5) -> DishSpec:
    """A :class:`DishSpec` from a dish mesh (``trimesh.Trimesh`` or a file path), given in
    the dish frame: axis z, the foot on z = 0.

    Args:
        grasp_inset: for a rotationally symmetric dish: the grasp point is on the rim,
            ``grasp_inset`` inside its outer radius on +x.
        grasp_frame: for any other object (a mug by its rim, a handled object), where no
            rim can be found from the mesh: the (7,) pose of the grasp frame in the mesh's
            frame, its origin at the grasp point, y along the fingers' closing axis and z
            towards the wrist. ``grasp_inset`` is then unused.
        tilt_deg, friction, mass: the floor touches' tilt, the friction and the mass.
    """
    from ..geometry.support_geometry import load_mesh

    mesh = load_mesh(mesh)
    for arg, v in (("friction", friction), ("mass", mass)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{arg} must be a finite number > 0, got {v!r}")
    if not (isinstance(tilt_deg, (int, float)) and 0 < tilt_deg < 90):
        raise ValueError(f"tilt_deg must be a number in (0, 90), got {tilt_deg!r}")
    v = np.asarray(mesh.vertices)
    radius = float(np.hypot(v[:, 0], v[:, 1]).max())
    depth = float(v[:, 2].max() - v[:, 2].min())
    if grasp_frame is not None:
        grasped, axis, centre, frame = _in_frame(mesh, _check_grasp_frame(grasp_frame, v))
        return DishSpec(name, grasped, radius, depth, axis, centre, _floor_touches(tilt_deg),
                        frame, friction, mass)
    if not (isinstance(grasp_inset, (int, float)) and 0 <= grasp_inset
            and radius - grasp_inset > 1e-6 * radius):
        raise ValueError(f"grasp_inset must be in [0, {radius:g}) (the rim's radius), got "
                         f"{grasp_inset!r}")
    grasped, axis, centre, frame = _as_grasp_frame(mesh, radius - grasp_inset)
    return DishSpec(name, grasped, radius, depth, axis, centre, _floor_touches(tilt_deg),
                    frame, friction, mass)


def dinner_plate(**kwargs) -> DishSpec:
    """A dinner plate: 26 cm across, 2 cm high, 4 mm thick, a foot ring, a 16 deg rim
    tapering to its lip (the hull is the foot ring and the lip: 64 vertices)."""
    profile = [(0.0, 0.003), (0.058, 0.003), (0.060, 0.0), (0.072, 0.0), (0.074, 0.003),
               (0.130, 0.020), (0.085, 0.007), (0.0, 0.007)]
    return dish_from_mesh(revolve_profile(profile), "dinner plate", **kwargs)


def deep_plate(**kwargs) -> DishSpec:
    """A deep plate (a wide, straight-walled bowl): 20 cm across, 5 cm deep, 4 mm walls at
    48 deg, a foot ring."""
    profile = [(0.0, 0.004), (0.033, 0.004), (0.035, 0.0), (0.045, 0.0), (0.100, 0.050),
               (0.094, 0.050), (0.041, 0.008), (0.0, 0.008)]
    return dish_from_mesh(revolve_profile(profile), "deep plate", grasp_inset=0.010,
                          mass=0.45, **kwargs)


def saucer(**kwargs) -> DishSpec:
    """A saucer: 16 cm across, 1.6 cm high, 4 mm thick, a 20 deg rim tapering to its lip."""
    profile = [(0.0, 0.003), (0.032, 0.003), (0.034, 0.0), (0.042, 0.0), (0.044, 0.003),
               (0.080, 0.016), (0.051, 0.007), (0.0, 0.007)]
    return dish_from_mesh(revolve_profile(profile), "saucer", grasp_inset=0.010, mass=0.2,
                          **kwargs)


# ---------------------------------------------------------------------------- MuJoCo scenes
def _sim_pieces(spec: DishSpec) -> list[np.ndarray]:
    """The dish's convex pieces for MuJoCo (CoACD, cached on disk), grasp frame."""
    from ..geometry import convex_decomposition

    return convex_decomposition(spec.mesh, threshold=0.05)


def _dish_assets_and_geoms(spec: DishSpec, indent: str = "\n        ") -> tuple:
    """``(contact, assets, geoms)``: the contact attributes of every geom of the dish's
    scenes, and the MJCF assets and geoms (named dish0, dish1, ...) of its convex pieces."""
    contact = f'friction="{spec.friction} 0.005 0.0001" solref="0.004 1"'
    pieces = _sim_pieces(spec)
    assets = "".join(_mesh_xml(f"dish{k}", v) for k, v in enumerate(pieces))
    geoms = indent.join(f'<geom name="dish{k}" type="mesh" mesh="dish{k}" '
                        f'mass="{spec.mass / len(pieces):.6g}" {contact} '
                        f'rgba="0.92 0.92 0.88 1"/>' for k in range(len(pieces)))
    return contact, assets, geoms


def _finger_geoms() -> str:
    """Two fingers and a palm, drawn only (contype 0): the grasp is the weld."""
    style = 'contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"'
    return (f'<geom type="box" size="0.012 0.004 0.025" pos="0 0.009 -0.028" {style}/>'
            f'<geom type="box" size="0.012 0.004 0.025" pos="0 -0.009 -0.028" {style}/>'
            f'<geom type="box" size="0.02 0.02 0.004" pos="0 0 0" {style}/>')


def touch_scene_xml(spec: DishSpec, grasp_offset: np.ndarray, timestep: float = 0.001) -> str:
    """MJCF of the floor touches with the dish held at ``grasp_offset`` (7,) (gripper frame)."""
    contact, assets, geoms = _dish_assets_and_geoms(spec)
    inv = _invert(grasp_offset)
    dish = (f'{_finger_geoms()}<body name="dish" pos="{_quat_str(grasp_offset[:3])}" '
            f'quat="{_quat_str(grasp_offset[3:])}">{geoms}'
            f'<site name="ft" pos="{_quat_str(inv[:3])}" quat="{_quat_str(inv[3:])}"/></body>')
    floor = f'<geom name="floor" type="plane" size="1 1 0.1" {contact}/>'
    return held_object_scene_xml("dish_touches", timestep, assets, floor, dish)


def _approach_pose(spec: DishSpec, touch: Touch) -> np.ndarray:
    """Gripper pose that puts the *nominal* dish's lowest point at ``touch.tip``."""
    q = axis_angle_to_quaternion(torch.tensor(touch.tilt, dtype=torch.float64)).numpy()
    R = _rotation(q)
    Rn = _rotation(spec.nominal[3:])
    pts = (R @ (Rn @ np.asarray(spec.mesh.vertices).T + spec.nominal[:3, None])).T
    return np.concatenate((np.asarray(touch.tip) - pts[np.argmin(pts[:, 2])], q))


def start_pose(spec: DishSpec, touch: Touch, start_height: float = 0.07) -> np.ndarray:
    """(7,) the gripper pose where :func:`simulate_touches` starts ``touch``: the nominal
    dish's lowest point ``start_height`` above the floor."""
    start = _approach_pose(spec, touch)
    start[2] += start_height - touch.tip[2]
    return start


def simulate_touches(spec: DishSpec, xi: np.ndarray, *, force_threshold: float = 15.0,
                     fast: float = 0.02, slow: float = 0.0005, start_height: float = 0.07,
                     settle_s: float = 0.3, max_travel: float = 0.15, touches=None):
    """The floor touches (default: the spec's) with the dish held at grasp offset ``xi`` (3,).

    Each touch starts with the nominal dish's lowest point ``start_height`` above the floor
    (the true dish, up to 15 mm and 10 deg off, swings its far rim by several cm), moves
    down fast until the first contact (0.5 N), backs off 3 mm, and then moves down slowly
    until the sensed force passes ``force_threshold``; the scene then settles.

    Returns ``(gamma (T, 6), gripper_poses (T, 7))``: the settled force/torque readings and
    the settled gripper poses.
    """
    mujoco = require("mujoco", "simulating touches")

    offset = spec.parameterization()(torch.as_tensor(xi, dtype=torch.float64)).numpy()
    model = mujoco.MjModel.from_xml_string(touch_scene_xml(spec, offset))
    dt = model.opt.timestep
    gammas, poses = [], []
    for touch in spec.touches if touches is None else touches:
        data = mujoco.MjData(model)
        start = start_pose(spec, touch, start_height)
        data.qpos[:7] = start
        data.mocap_pos[0], data.mocap_quat[0] = start[:3], start[3:]
        mujoco.mj_forward(model, data)
        if np.linalg.norm(data.sensordata[:3]) > 0:
            raise RuntimeError(f"touch {touch} starts in contact")
        d = np.asarray(touch.direction, dtype=float)
        travelled = guarded_move(model, data, d, fast, 0.5, max_travel, touch)
        data.mocap_pos[0] = data.qpos[:3] - 0.003 * d  # found the floor: back off 3 mm,
        for _ in range(int(0.15 / dt)):  # let go, then come back slowly
            mujoco.mj_step(model, data)
        guarded_move(model, data, d, slow, force_threshold, max_travel, touch, travelled)
        gamma, pose = settle(model, data, settle_s)
        gammas.append(gamma)
        poses.append(pose)
    return np.stack(gammas), np.stack(poses)


@dataclass
class DishDataset(NoisyReadings):
    """``N`` grasps of one dish: truths, noise-free readings and gripper poses (float64).

    Attributes:
        xi: (N, 3) true grasp offsets.
        gamma: (N, T, 6) readings without noise.
        gripper_poses: (N, T, 7) settled gripper poses.
    """

    spec: DishSpec
    xi: torch.Tensor
    gamma: torch.Tensor
    gripper_poses: torch.Tensor


def sample_offsets(n: int, generator: torch.Generator, *, max_shift: float = MAX_SHIFT,
                   max_angle_deg: float = MAX_ANGLE_DEG) -> torch.Tensor:
    """(n, 3) grasp offsets uniform in ``±max_shift`` (m) and ``±max_angle_deg`` (the
    peg-in-hole sampler with the dishes' range)."""
    return _planar_offsets(n, generator, max_shift=max_shift, max_angle_deg=max_angle_deg)


def generate_grasps(spec: DishSpec, n: int, *, seed: int = 0,
                    progress: bool = False) -> DishDataset:
    """Simulate the touches of ``n`` random grasps (their own random stream, ``seed``)."""
    gen = torch.Generator().manual_seed(104729 + seed)
    xi = sample_offsets(n, gen)
    it = range(n)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"MuJoCo {spec.name} touches", leave=False)
    out = [simulate_touches(spec, xi[i].numpy()) for i in it]
    g, p = (torch.as_tensor(np.stack(a)) for a in zip(*out))
    return DishDataset(spec, xi, g, p)


# ---------------------------------------------------------------------------- estimation set-up
FLOOR_HALF = 0.3  # the estimator's floor: a 0.6 m cube under z = 0 (see floor_geometry)


def floor_geometry(p: float = 300.0, dtype=torch.float64):
    """``(geometry, pose)`` of the floor for the estimator: a cube of side 0.6 m, fitted at
    exponent ``p``, posed so that its smoothed top face is at z = 0 where the dishes touch
    (above the cube's centre). A thick body keeps the growth distance well conditioned; at
    ``p = 300`` the smoothed face stays within 0.2 mm of flat over the touch region."""
    from ..geometry import SupportGeometry

    h = FLOOR_HALF
    box = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    geom = SupportGeometry.fit_polytope(torch.as_tensor(box, dtype=dtype), p)
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype)
    top = float(geom.support(up)[0])  # about the cube's own centre (the origin)
    return geom, torch.tensor([0.0, 0.0, -top, 1.0, 0.0, 0.0, 0.0], dtype=dtype)


def dish_geometry(spec: DishSpec, p: float = 300.0, max_vertices: int | None = None,
                  dtype=torch.float64, learnable: bool = False):
    """The dish for the estimator: its hull fitted at ``p`` within ``DISH_TOLERANCE``
    (:meth:`SupportGeometry.from_mesh`; ``support_bounds`` says how close), with as many
    vertices as the tolerance needs (64 for the built-in dishes), or at most
    ``max_vertices`` (which warns where that many cannot meet the tolerance)."""
    from ..geometry import SupportGeometry

    return SupportGeometry.from_mesh(spec.mesh, p, max_vertices=max_vertices,
                                     tolerance=DISH_TOLERANCE, dtype=dtype,
                                     learnable=learnable)


def nominal_model(spec: DishSpec, *, p: float = 300.0, max_vertices: int | None = None,
                  k1: float = 1e3, k2: float = 3e2, smoothing: float = 1e-3, covariance=None,
                  dtype=torch.float64):
    """The estimator's :class:`~torchgpe.estimation.ContactModel`: the dish's smoothed hull
    (:func:`dish_geometry`) against the floor, a wrist sensor, the planar grasp offset."""
    from ..estimation import ContactModel, WristForceTorqueSensor

    floor, floor_pose = floor_geometry(p, dtype)
    return ContactModel(dish_geometry(spec, p, max_vertices, dtype), floor,
                        spec.parameterization(dtype), WristForceTorqueSensor(),
                        friction=spec.friction, k1=k1, k2=k2, smoothing=smoothing,
                        covariance=covariance, environment_pose=floor_pose,
                        horizon=float("inf"))


def offset_prior(dtype=torch.float64, *, max_shift: float = MAX_SHIFT,
                 max_angle_deg: float = MAX_ANGLE_DEG, bounds_factor: float = 1.0):
    """``(prior, bounds)`` over the grasp offsets (see ``peg_in_hole.offset_prior``)."""
    from .peg_in_hole import offset_prior as planar_prior

    return planar_prior(dtype, max_shift=max_shift, max_angle_deg=max_angle_deg,
                        bounds_factor=bounds_factor)


# ---------------------------------------------------------------------------- the rack
@dataclass(frozen=True)
class RackSpec:
    """A dish rack: a base plate and rows of tines (thin vertical bars) between slots.

    Slots run along world x; slot ``k`` is centred at ``y = (k - (slots - 1) / 2) *
    pitch``; each tine row has three tines, at ``x = -tine_x, 0, tine_x``. ``width`` is the clear gap between two tine
    rows (the dish's depth plus the clearance).

    Attributes:
        width, pitch, slots: slot gap, slot spacing (m) and count.
        tine_height: above the base's top; tine_size: the bars' square side.
        base_top: the base plate's top (m above the floor).
    """

    width: float
    slots: int = 3
    tine_height: float = 0.10
    tine_size: float = 0.006
    tine_x: float = 0.06
    base_top: float = 0.01
    friction: float = 0.6

    @property
    def pitch(self) -> float:
        return self.width + self.tine_size

    def slot_y(self, k: int) -> float:
        return (k - (self.slots - 1) / 2) * self.pitch

    def slot_bounds(self, k: int) -> tuple[float, float]:
        """The clear gap ``(y_lo, y_hi)`` of slot ``k`` between its two tine rows."""
        y = self.slot_y(k)
        return y - self.width / 2, y + self.width / 2

    def tine_rows(self) -> list[float]:
        """The y of every tine row (one between, and one outside, every slot)."""
        return [self.slot_y(0) - self.pitch / 2 + k * self.pitch for k in range(self.slots + 1)]


def rack_for(spec: DishSpec, clearance: float = 0.006, **kwargs) -> RackSpec:
    """A rack whose slots fit ``spec`` with ``clearance`` to spare (the issue: a few mm)."""
    return RackSpec(width=spec.depth + clearance, **kwargs)


def _rack_geoms(rack: RackSpec) -> str:
    mu = f'friction="{rack.friction} 0.005 0.0001" solref="0.004 1"'
    half_y = (rack.slots + 1) * rack.pitch / 2 + 0.02
    out = [f'<geom name="base" type="box" size="0.2 {half_y:.6g} {rack.base_top / 2:.6g}" '
           f'pos="0 0 {rack.base_top / 2:.6g}" {mu} rgba="0.55 0.45 0.35 1"/>']
    h, t = rack.tine_height / 2, rack.tine_size / 2
    for r, y in enumerate(rack.tine_rows()):
        for k, x in enumerate((-rack.tine_x, 0.0, rack.tine_x)):
            out.append(f'<geom name="tine{r}_{k}" type="box" size="{t:.6g} {t:.6g} '
                       f'{h:.6g}" pos="{x:.6g} {y:.6g} {rack.base_top + h:.6g}" '
                       f'{mu} rgba="0.7 0.7 0.75 1"/>')
    return "\n    ".join(out)


def placement_scene_xml(spec: DishSpec, rack: RackSpec, grasp_offset: np.ndarray,
                        timestep: float = 0.001) -> str:
    """MJCF of the placement: gravity on, the rack on the floor, the gripper welded to a
    mocap target, the dish a free body welded to the gripper at ``grasp_offset`` (the
    ``grasp`` equality, switched off at release)."""
    mu, assets, geoms = _dish_assets_and_geoms(spec)
    rel = " ".join(f"{v:.12g}" for v in grasp_offset)
    return f"""
<mujoco model="dish_placing">
  <option gravity="0 0 -9.81" timestep="{timestep}" cone="elliptic" impratio="10"/>
  <asset>{assets}</asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" {mu}/>
    {_rack_geoms(rack)}
    <body name="target" mocap="true"/>
    <body name="gripper">
      <freejoint/>
      <inertial pos="0 0 0" mass="5.0" diaginertia="0.05 0.05 0.05"/>
      {_finger_geoms()}
    </body>
    <body name="dish">
      <freejoint/>
      {geoms}
    </body>
  </worldbody>
  <equality>
    <weld name="arm" body1="gripper" body2="target" solref="0.004 1"/>
    <weld name="grasp" body1="gripper" body2="dish" relpose="{rel}" solref="0.005 1"/>
  </equality>
</mujoco>"""


def _compose(a, b) -> np.ndarray:
    return pose_compose(torch.as_tensor(np.asarray(a, dtype=float)),
                        torch.as_tensor(np.asarray(b, dtype=float))).numpy()


def placement_pose(spec: DishSpec, rack: RackSpec, xi, slot: int = 1,
                   lift: float = 0.003) -> np.ndarray:
    """The gripper pose (7,) that stands the dish, held at grasp offset ``xi`` (as the
    estimator believes it), upright in ``slot``: its axis along world +y, centred in the
    gap, the grasp point on top and its lowest point ``lift`` above the base."""
    # the dish frame in the world: its x (towards the grasp point) up, its axis along +y
    from trimesh.transformations import quaternion_from_matrix

    T = np.eye(4)
    T[:3, :3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]  # x->z, y->x, z->y
    # the foot's plane at depth/2 before the gap's centre line, so the dish spans the gap's
    # middle; its lowest point (the rim opposite the grasp) radius below the axis
    pos = np.array([0.0, rack.slot_y(slot) - spec.depth / 2,
                    rack.base_top + lift + spec.radius])
    X_wd = np.concatenate((pos, quaternion_from_matrix(T)))
    grasp = spec.parameterization()(torch.as_tensor(np.asarray(xi, dtype=float))).numpy()
    X_gd = _compose(grasp, spec.dish_frame)
    return _compose(X_wd, _invert(X_gd))


@dataclass
class PlacementOutcome:
    """What happened to one placement (see :func:`placement_success`)."""

    success: bool
    reason: str
    dish_pose: np.ndarray  # (7,) final pose of the grasp frame in the world
    max_rack_penetration: float  # metres, deepest contact with a tine or the base
    lowest: np.ndarray  # (3,) the dish's lowest point at the end


def placement_success(spec: DishSpec, rack: RackSpec, dish_pose: np.ndarray, slot: int,
                      max_rack_penetration: float, *, penetration_tol: float = 1e-3,
                      rest_tol: float = 3e-3, max_lean_deg: float = 30.0):
    """The success test: ``(success, reason)`` for the dish's final pose.

    A placement succeeds when, 2 s after release:

    - the dish's lowest point lies between the slot's two tine rows (in y) and within the
      rack's length (in x), and rests on the base (at most ``rest_tol`` above it);
    - every point of the dish below the tines' tops lies within the slot's gap, widened by
      half a tine (no part of it is in a neighbouring slot or on a tine);
    - it stands: its axis is within ``max_lean_deg`` of horizontal;
    - no tine, and not the base, was ever penetrated by more than ``penetration_tol``
      (MuJoCo's soft contacts give a fraction of a millimetre at these forces; more is a
      dish driven into the rack by the arm).
    """
    R = _rotation(dish_pose[3:])
    v = np.asarray(spec.mesh.vertices) @ R.T + dish_pose[:3]
    low = v[np.argmin(v[:, 2])]
    y_lo, y_hi = rack.slot_bounds(slot)
    slack = rack.tine_size / 2
    axis = R @ spec.axis
    lean = math.degrees(math.asin(min(1.0, abs(float(axis[2])))))
    below = v[v[:, 2] < rack.base_top + rack.tine_height]
    if max_rack_penetration > penetration_tol:
        return False, f"the rack was penetrated by {max_rack_penetration * 1e3:.2f} mm"
    if not (y_lo <= low[1] <= y_hi and abs(low[0]) <= 0.2):
        return False, f"the lowest point is outside the slot (y = {low[1] * 1e3:.1f} mm)"
    if low[2] > rack.base_top + rest_tol:
        return False, f"the dish does not rest on the base ({(low[2] - rack.base_top) * 1e3:.1f} mm above)"
    if below.size and (below[:, 1].min() < y_lo - slack or below[:, 1].max() > y_hi + slack):
        return False, "the dish leaves its slot below the tines' tops"
    if lean > max_lean_deg:
        return False, f"the dish lies down (axis {lean:.0f} deg from horizontal)"
    return True, "standing in the slot"


def simulate_placement(spec: DishSpec, rack: RackSpec, xi_true, xi_used, *, slot: int = 1,
                       approach: float = 0.15, speed: float = 0.05, hold_s: float = 2.0,
                       frames: list | None = None) -> PlacementOutcome:
    """Execute one placement in MuJoCo: the dish is held at ``xi_true``; the gripper goes to
    :func:`placement_pose` for ``xi_used`` (the estimate), ``approach`` above it, straight
    down into the slot, releases, withdraws, and the scene runs ``hold_s`` more seconds.
    ``frames``, a list, collects ``(t, dish_pose)`` for drawing."""
    mujoco = require("mujoco", "simulating touches")

    offset = spec.parameterization()(torch.as_tensor(np.asarray(xi_true, dtype=float))).numpy()
    model = mujoco.MjModel.from_xml_string(placement_scene_xml(spec, rack, offset))
    data = mujoco.MjData(model)
    dt = model.opt.timestep
    goal = placement_pose(spec, rack, xi_used, slot)
    start = goal.copy()
    start[2] += approach
    dish0 = _compose(start, offset)
    data.qpos[:7] = start
    data.qpos[7:14] = dish0
    data.mocap_pos[0], data.mocap_quat[0] = start[:3], start[3:]
    mujoco.mj_forward(model, data)
    dish_geoms = {i for i in range(model.ngeom) if model.geom(i).name.startswith("dish")}
    rack_geoms = {i for i in range(model.ngeom)
                  if model.geom(i).name.startswith("tine") or model.geom(i).name == "base"}
    worst = 0.0

    def step():
        nonlocal worst
        mujoco.mj_step(model, data)
        for c in data.contact[:data.ncon]:
            if (c.geom1 in rack_geoms and c.geom2 in dish_geoms) or \
                    (c.geom2 in rack_geoms and c.geom1 in dish_geoms):
                worst = max(worst, -float(c.dist))
        if frames is not None and int(round(data.time / dt)) % 20 == 0:
            frames.append((data.time, data.qpos[7:14].copy()))

    for _ in range(int(approach / speed / dt)):  # straight down
        data.mocap_pos[0] = data.mocap_pos[0] - np.array([0.0, 0.0, speed * dt])
        step()
    data.mocap_pos[0] = goal[:3]
    for _ in range(int(0.3 / dt)):
        step()
    data.eq_active[model.equality("grasp").id] = 0  # release
    for _ in range(int(0.5 / dt)):  # withdraw upwards
        data.mocap_pos[0] = data.mocap_pos[0] + np.array([0.0, 0.0, 0.2 * dt])
        step()
    for _ in range(int(hold_s / dt)):
        step()
    pose = data.qpos[7:14].copy()
    pose[3:] /= np.linalg.norm(pose[3:])
    ok, reason = placement_success(spec, rack, pose, slot, worst)
    R = _rotation(pose[3:])
    v = np.asarray(spec.mesh.vertices) @ R.T + pose[:3]
    return PlacementOutcome(ok, reason, pose, worst, v[np.argmin(v[:, 2])])
