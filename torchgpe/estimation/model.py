"""The measurement model of Problem 1: ``xi -> residuals`` through contact features and forces.

For a parameter ``xi``, steps ``t = 1..T`` with holding-frame poses ``frame_pose[t]`` and
readings ``gamma[t]``::

    object pose   X_t = frame_pose[t] ∘ parameterization(xi)
    features      growth distance of every object piece against every environment piece
                  (m = m_obj * m_env contacts): gaps g_k = sigma_k - 1, points, normals
    low level     f_t = argmin 1/2 ||gamma_t - P_t A_t f||^2 + 1/2 sum_k w_k ||f_k||^2 (eq. 10),
                  w_k = k2 * relu(g_k)^2, in the friction cones
    residuals     r = [ L^{-1} (gamma_t - P_t A_t f_t) ]_t  ++  [ sqrt(k1) relu(-g_k) ]_{t,k}

so the high-level cost (eq. 11) is ``1/2 ||r||^2`` with ``Sigma = L L^T``. ``A_t`` is the
contacts' activity (:func:`contact_activity`): 1 everywhere unless the model has a finite
``horizon``, beyond which a contact takes no force at all, so that a broad phase
(:meth:`ContactModel.broad_phase`) can drop the pairs that cannot come that close and give
the same estimate.
"""

from __future__ import annotations

import contextlib
import contextvars
import weakref
from typing import Callable, NamedTuple

import torch
from torch import nn

from .._status import SolverStatus
from ..backend import check_backend, select
from .._validation import (as_tensor, broadcast_batch, check_float_tensor,
                           check_quaternions, check_same_dtype_device, scale)
from ..contact.growth_distance import _differentiable, growth_distance, growth_distance_tangent
from ..forces.layer import ContactForceLayer, covariance_whitener
from ..geometry.pose import pose_compose, pose_compose_tangent
from ..geometry.support_geometry import SupportCompound, SupportGeometry

__all__ = ["ContactModel", "ModelOutput", "contact_activity"]

#: the largest exponent :meth:`ContactModel.sharpened` goes to (eq. 4 is evaluated stably
#: there; the growth distance converges at it on the peg-in-hole bodies)
MAX_SHARP_P = 1000.0


#: The contacts' horizon of every constructor (:class:`ContactModel`,
#: :meth:`~ContactModel.from_meshes`, :meth:`~ContactModel.from_polytopes`): a pair whose
#: bodies must grow by a quarter to touch takes no force, one that must grow by an eighth
#: its full weight. A gap ``sigma - 1`` is a relative growth of both bodies about their
#: centres, so the horizon scales with the bodies' sizes: for a peg of radius 2 cm beside a
#: piece of radius 2 cm it reaches about 1 cm out.
DEFAULT_HORIZON = 0.25


def contact_activity(gap: torch.Tensor, horizon: float):
    """``(a, da/dgap)``: the weight with which a contact of gap ``g = sigma - 1`` enters
    the readings, 1 up to ``horizon / 2``, falling as a quintic smoothstep (C^2) to 0 at
    ``horizon`` and 0 beyond it; 1 everywhere for ``horizon = inf``."""
    if horizon == float("inf"):
        return torch.ones_like(gap), torch.zeros_like(gap)
    u = ((horizon - gap) / (0.5 * horizon)).clamp(0.0, 1.0)
    a = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    da = (-2.0 / horizon) * 30.0 * (u * (1.0 - u)) ** 2
    return a, da


class ModelOutput(NamedTuple):
    """One evaluation, shaped ``batch (..., T, ...)``.

    Attributes:
        residual: (..., R) stacked residuals, ``R = T * (n + m)``.
        cost: (...) ``1/2 ||residual||^2``.
        forces: (..., T, 3m) low-level contact forces ``[f_n, f_t1, f_t2]`` per contact.
        predicted: (..., T, n) predicted readings ``P f``.
        gaps: (..., T, m) growth-distance gaps ``sigma - 1``.
        normals: (..., T, m_obj, m_env, 3) contact normals (object -> environment), the
            shape ``initial_normal`` takes for warm starts.
        converged: (...) bool, every growth distance converged.
    """

    residual: torch.Tensor
    cost: torch.Tensor
    forces: torch.Tensor
    predicted: torch.Tensor
    gaps: torch.Tensor
    normals: torch.Tensor
    converged: torch.Tensor

    @property
    def trusted_cost(self) -> torch.Tensor:
        """``cost`` where every contact feature converged, else ``inf`` (not to be used)."""
        return torch.where(self.converged, self.cost, torch.full_like(self.cost, float("inf")))


def _forward_ad_tangents(fn, args, tangents, k: int):
    """``fn(*args)`` and its tangents (..., k, *C) by forward-mode AD on a k-fold batch:
    the fallback for parameterizations and sensors without a ``linearize`` method.

    ``args`` are (..., *C_a) tensors, ``tangents`` their (..., k, *C_a) tangents or None
    (held fixed); ``C_a`` holds ``ndim`` trailing dims given with each arg as ``(t, ndim)``.
    """
    import torch.autograd.forward_ad as fwAD

    with fwAD.dual_level():
        duals = []
        for (a, nd), da in zip(args, tangents):
            rep = a.unsqueeze(-nd - 1).expand(a.shape[:a.ndim - nd] + (k,) + a.shape[a.ndim - nd:])
            duals.append(rep if da is None else fwAD.make_dual(
                rep.contiguous(), da.expand(rep.shape).contiguous()))
        out = fn(*duals)
        primal, tangent = fwAD.unpack_dual(out)
    nd_out = out.ndim - duals[0].ndim + args[0][1]  # component dims of the output
    value = primal.select(primal.ndim - nd_out - 1, 0)
    if tangent is None:
        tangent = torch.zeros_like(primal)
    return value, tangent


def _check_terms(terms, num_parameters: int, dtype: torch.dtype) -> nn.ModuleList:
    """The cost terms on ``xi`` as a ``ModuleList``, each with ``residual``, ``jacobian``
    and ``num_rows``, and sized for ``num_parameters``: probed at ``xi = 0``, a term's
    rows must be ``(num_rows,)`` and its Jacobian ``(num_rows, num_parameters)``."""
    terms = list(terms)
    for i, t in enumerate(terms):
        if not all(hasattr(t, a) for a in ("residual", "jacobian", "num_rows")):
            raise TypeError("terms must have residual(xi), jacobian(xi) and num_rows "
                            f"(e.g. torchgpe.estimation.PriorTerm), got {type(t).__name__}")
        xi = torch.zeros(num_parameters, dtype=dtype)
        try:
            with torch.no_grad():
                shapes = (tuple(t.residual(xi).shape), tuple(t.jacobian(xi).shape))
        except RuntimeError as err:
            raise ValueError(f"terms[{i}] ({type(t).__name__}) does not apply to "
                             f"{num_parameters} parameters: {err}") from None
        want = ((int(t.num_rows),), (int(t.num_rows), num_parameters))
        if shapes != want:
            raise ValueError(f"terms[{i}] ({type(t).__name__}) must give residual rows "
                             f"{want[0]} and a Jacobian {want[1]} for {num_parameters} "
                             f"parameters, got {shapes[0]} and {shapes[1]}")
    return nn.ModuleList(terms)


def _as_compound(name: str, geom) -> SupportCompound:
    if isinstance(geom, SupportCompound):
        return geom
    if isinstance(geom, SupportGeometry):
        return SupportCompound([geom])
    raise TypeError(f"{name} must be a SupportGeometry or SupportCompound, got "
                    f"{type(geom).__name__}")


class ContactModel(nn.Module):
    """Residuals of the high-level problem (eq. 11) for a held object touching an environment.

    Args:
        object_geometry: ``SupportGeometry`` or ``SupportCompound`` in the object frame.
        environment_geometry: ``SupportGeometry`` or ``SupportCompound`` in the environment
            frame.
        parameterization: ``nn.Module`` or callable ``xi (..., n_xi) -> (..., 7)`` object pose
            in the holding frame (e.g. :class:`PlanarGraspOffset`); ``num_parameters``
            attribute or the ``num_parameters`` argument gives ``n_xi``.
        sensor: measurement model ``(point, force_normal, frame_pose) -> P (..., n, 3m)``
            with a ``num_measurements`` attribute, e.g. :class:`WristForceTorqueSensor`.
        friction: ``mu > 0`` of every contact.
        k1: penetration penalty (eq. 11), on the dimensionless gap ``sigma - 1``.
        k2: complementarity penalty, ``w_k = k2 * relu(g_k)^2`` (Sec. IV-B.2).
        smoothing: barrier weight of the smoothed friction cone, in ``N^2`` units of the
            force problem (0: exact cones).
        horizon: the gap ``sigma - 1`` beyond which a contact takes no force
            (:func:`contact_activity`; its weight falls from 1 at ``horizon / 2``). With a
            finite horizon the estimators drop, before they solve, every pair that cannot
            come within it inside their bounds (:meth:`broad_phase`): the same estimate,
            in time that follows the pieces near the touches rather than the whole
            environment. Default :data:`DEFAULT_HORIZON` (0.25, every constructor's: a
            relative growth, so it scales with the bodies). ``inf``: every pair counts at
            every gap, as in eq. 10, and nothing is dropped (the peg-in-hole datasets'
            models, as in the paper).
        covariance: optional (n x n) ``Sigma`` of one step's reading noise: the readings'
            residuals are whitened by it (then ``smoothing`` and the penalties weigh
            against residuals in units of the noise), and the estimators take the noise as
            known (their fit test, ``s^2 = 1`` in the covariance).
        reading_scale: optional number or (n,) numbers, the readings' own units: their
            residuals are divided by it (``W = diag(1 / reading_scale)``) before they meet
            the penalties and the cone ``smoothing``, without a claim on the noise. Two
            sensors of the same contacts carry the same bias when each reading's scale is
            its gain per newton of contact force: 1 for a wrist F/T sensor's forces, the
            lever arm (m) for joint torques. Not with ``covariance``.
        environment_pose: (7,) pose of the environment frame; default identity.
        force_layer: optional prebuilt ``ContactForceLayer`` (default: native backend,
            which has forward-mode derivatives for Gauss-Newton Jacobians).
        num_parameters: ``n_xi`` when ``parameterization`` has no such attribute.
        backend: ``"auto"`` (default), ``"compiled"`` or ``"torch"``: the path of
            :meth:`linearize` and of the values-only forward (:func:`torchgpe.backend.select`
            decides it and says why; autograd through the model always runs on PyTorch).

    The defaults of ``friction``, ``k1``, ``k2`` and ``smoothing`` are the values of the
    peg-in-hole experiments (:func:`torchgpe.datasets.peg_in_hole.nominal_model`, Table I).
    """

    def __init__(self, object_geometry, environment_geometry, parameterization: Callable,
                 sensor: nn.Module, *, friction: float = 0.5, k1: float = 1e3,
                 k2: float = 3e2, smoothing: float = 1e-3, horizon: float = DEFAULT_HORIZON,
                 covariance=None, environment_pose: torch.Tensor | None = None,
                 force_layer: ContactForceLayer | None = None, num_parameters: int | None = None,
                 terms=(), backend: str = "auto", reading_scale=None):
        super().__init__()
        self.backend = check_backend(backend)
        self.object_geometry = _as_compound("object_geometry", object_geometry)
        self.environment_geometry = _as_compound("environment_geometry", environment_geometry)
        check_same_dtype_device("object_geometry", self.object_geometry.stacked()[0],
                                environment_geometry=self.environment_geometry.stacked()[0])
        self.parameterization = parameterization
        n_xi = num_parameters if num_parameters is not None else getattr(
            parameterization, "num_parameters", None)
        if n_xi is None or int(n_xi) != n_xi or n_xi < 1:
            raise ValueError("num_parameters must be a positive integer (the parameterization "
                             "has no num_parameters attribute)")
        self.num_parameters = int(n_xi)
        self.terms = _check_terms(terms, self.num_parameters, self.object_geometry.dtype)
        from .sensors import Sensor

        if not isinstance(sensor, Sensor):
            raise TypeError("sensor must implement torchgpe.estimation.Sensor (num_measurements, "
                            "frame_dim, frame_pose(frames), sensor(point, force_normal, frames)), "
                            f"got {type(sensor).__name__}")
        self.sensor = sensor
        self.num_measurements = int(sensor.num_measurements)
        for name, v in (("k1", k1), ("k2", k2), ("smoothing", smoothing)):
            if not (v >= 0 and v < float("inf")):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        self.k1, self.k2 = float(k1), float(k2)
        if not (isinstance(horizon, (int, float)) and horizon > 0):
            raise ValueError(f"horizon must be a number > 0 (inf: none), got {horizon!r}")
        self.horizon = float(horizon)
        self.num_contacts = len(self.object_geometry) * len(self.environment_geometry)
        # (T, m') environment piece per slot and step: a culled model's (see culled)
        self.piece_map: torch.Tensor | None = None
        if force_layer is None:  # a failed force solve flags its own problem (converged)
            force_layer = ContactForceLayer(self.num_contacts, self.num_measurements, friction,
                                            solver="native", smoothing=smoothing,
                                            on_failure="flag")
        elif force_layer.m != self.num_contacts or force_layer.n != self.num_measurements:
            raise ValueError(f"force_layer must have {self.num_contacts} contacts and "
                             f"{self.num_measurements} measurements, got {force_layer.m}, "
                             f"{force_layer.n}")
        self.force_layer = force_layer
        dtype = self.object_geometry.dtype
        if environment_pose is None:
            environment_pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=dtype)
        environment_pose = as_tensor(environment_pose)
        check_float_tensor("environment_pose", environment_pose, last_dims=(7,))
        self.register_buffer("environment_pose", environment_pose.detach().to(dtype).clone())
        if reading_scale is not None:
            if covariance is not None:
                raise ValueError("give covariance (the readings' noise) or reading_scale "
                                 "(their units), not both")
            rs = as_tensor(reading_scale)
            rs = (rs.detach() if torch.is_tensor(rs) else torch.as_tensor(rs)).to(dtype)
            rs = rs.reshape(-1).expand(self.num_measurements) if rs.numel() == 1 else rs
            if rs.shape != (self.num_measurements,) or not bool(
                    (torch.isfinite(rs) & (rs > 0)).all()):
                raise ValueError(f"reading_scale must be a positive number or "
                                 f"{self.num_measurements} positive numbers, got "
                                 f"{reading_scale!r}")
            covariance = torch.diag(rs * rs)
        #: whether the whitener is the readings' noise (a ``covariance``), not their units
        self.whitens_noise = reading_scale is None and covariance is not None
        self.register_buffer("whitener",
                             covariance_whitener(covariance, self.num_measurements, dtype))

    @classmethod
    def from_polytopes(cls, object_polytope, environment_polytopes, parameterization,
                       sensor: nn.Module, *, p: float = 150.0, learnable: bool = False,
                       dtype=torch.float64, **kwargs) -> "ContactModel":
        """A model from sharp convex polytopes (or meshes), as the experiments build theirs.

        Each polytope is an ``(n, 3)`` array or tensor of vertices, or a ``trimesh.Trimesh``
        (its convex hull is used), and becomes the smooth body fitted to it
        (:meth:`SupportGeometry.fit_polytope`, exponent ``p``; ``learnable`` for the
        object). A non-convex environment is given as its convex pieces (for example
        from :meth:`SupportCompound.from_mesh_decomposition`, or by hand).

        Args:
            object_polytope: the held object.
            environment_polytopes: one polytope or a list of them (the pieces).
            parameterization, sensor, kwargs: as the constructor.
        """
        def vertices(poly):
            if hasattr(poly, "convex_hull"):  # a trimesh.Trimesh
                poly = poly.convex_hull.vertices
            return torch.as_tensor(poly, dtype=dtype)

        obj = SupportGeometry.fit_polytope(vertices(object_polytope), p,
                                           learnable=learnable)
        single = as_tensor(environment_polytopes)
        if hasattr(environment_polytopes, "convex_hull") or (
                torch.is_tensor(single) and single.ndim == 2):
            environment_polytopes = [environment_polytopes]
        env = SupportCompound([SupportGeometry.fit_polytope(vertices(v), p)
                               for v in environment_polytopes])
        return cls(obj, env, parameterization, sensor, **kwargs)

    @classmethod
    def from_meshes(cls, object_mesh, environment, parameterization, sensor=None, *,
                    tolerance: float | None = None, decompose_object: bool = False,
                    decomposition: dict | None = None, floor_size: float = 0.6,
                    horizon: float = DEFAULT_HORIZON, dtype=torch.float64,
                    **kwargs) -> "ContactModel":
        """A ready model from a user's own meshes: the held object and its environment.

        Args:
            object_mesh: the object, a ``trimesh.Trimesh`` or a file ``trimesh.load``
                reads, in the object frame (the frame ``parameterization`` poses). Its
                convex hull, within ``tolerance`` (:meth:`SupportGeometry.from_mesh`), or
                with ``decompose_object`` its CoACD pieces.
            environment: a mesh or file in the environment frame, decomposed into convex
                pieces by CoACD (:meth:`SupportCompound.from_mesh_decomposition`, cached on
                disk; a convex mesh stays one piece), or ``"floor"``: the plane z = 0 of
                the environment frame (a cube of side ``floor_size`` below it, fitted at
                p = 300, whose smoothed top face is flat to 0.2 mm over 10 cm).
            parameterization: ``xi -> object pose`` in the holding frame (e.g.
                :class:`PlanarGraspOffset`).
            sensor: default :class:`WristForceTorqueSensor` at the holding frame.
            tolerance: the bodies' relative support error (default 0.5%,
                ``torchgpe.geometry.support_geometry.MESH_TOLERANCE``).
            decomposition: arguments of :func:`torchgpe.geometry.convex_decomposition`
                (``threshold``, ``cache_dir``, ...).
            horizon: the contacts' horizon (default :data:`DEFAULT_HORIZON`, 0.25: a pair
                whose bodies must grow by a quarter to touch takes no force, and one that
                must grow by an eighth its full weight), with which the estimators drop
                the pairs that cannot touch within their bounds.
            kwargs: the constructor's (``friction``, ``k1``, ``k2``, ``smoothing``,
                ``covariance``, ``environment_pose``, ...). Their defaults (mu = 0.5, k1 =
                1e3, k2 = 3e2, smoothing 1e-3) are those of the peg-in-hole and
                dish-placing experiments.

        The growth centres are the pieces' centroids (of their kept vertices).
        """
        from ..geometry.support_geometry import MESH_TOLERANCE, load_mesh
        from .sensors import WristForceTorqueSensor

        tol = MESH_TOLERANCE if tolerance is None else tolerance
        decomposition = dict(decomposition or {})
        if decompose_object:
            obj = SupportCompound.from_mesh_decomposition(load_mesh(object_mesh, "object_mesh"),
                                                          tolerance=tol, dtype=dtype,
                                                          **decomposition)
        else:
            obj = SupportGeometry.from_mesh(load_mesh(object_mesh, "object_mesh"),
                                            tolerance=tol, dtype=dtype)
        if isinstance(environment, str) and environment == "floor":
            env = _floor(floor_size, dtype)
        else:
            mesh = load_mesh(environment, "environment")
            if _is_convex(mesh):
                env = SupportGeometry.from_mesh(mesh, tolerance=tol, dtype=dtype)
            else:
                env = SupportCompound.from_mesh_decomposition(mesh, tolerance=tol, dtype=dtype,
                                                              **decomposition)
        return cls(obj, env, parameterization,
                   WristForceTorqueSensor() if sensor is None else sensor,
                   horizon=horizon, **kwargs)

    @property
    def dtype(self) -> torch.dtype:
        return self.object_geometry.dtype

    def with_terms(self, terms) -> "ContactModel":
        """A model that shares this one's bodies, sensor, force layer and settings, with
        ``terms`` (a list of cost terms on ``xi``) instead of this one's."""
        import copy

        new = copy.copy(self)
        new._modules = dict(self._modules)
        new._buffers = dict(self._buffers)
        new._parameters = dict(self._parameters)
        new.terms = _check_terms(terms, self.num_parameters, self.dtype)
        return new

    def sharpened(self, p_factor: float, smoothing_factor: float = 1.0, *,
                  max_p: float = MAX_SHARP_P) -> "ContactModel":
        """This model with sharper bodies and cones: every body at ``min(p * p_factor,
        max_p)`` (never below its own ``p``; :meth:`SupportGeometry.at_p`, which refits
        the bodies that a constructor fitted to a polytope or a mesh) and the friction
        cones' smoothing times ``smoothing_factor``. It shares the sensor, the
        parameterization, the terms, the whitener and every other setting; the bodies'
        vertices and exponents are functions of this model's (differentiable where they
        are learnable). The estimators' continuation (``sharpen``) runs on it."""
        import copy

        for name, v in (("p_factor", p_factor), ("smoothing_factor", smoothing_factor),
                        ("max_p", max_p)):
            if not (isinstance(v, (int, float)) and 0 <= v < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not p_factor >= 1.0:
            raise ValueError(f"p_factor must be >= 1 (a sharper body), got {p_factor!r}")
        if self.piece_map is not None:
            raise ValueError("this model is culled: sharpen the model it came from")

        def sharp(compound):
            pieces = []
            for pc in compound.pieces:
                p = float(pc.p.detach())
                pieces.append(pc.at_p(max(p, min(p * p_factor, max_p))) if p < max_p else pc)
            return SupportCompound(pieces)

        new = copy.copy(self)
        new._modules = dict(self._modules)
        new._buffers = dict(self._buffers)
        new._parameters = dict(self._parameters)
        new.object_geometry = sharp(self.object_geometry)
        new.environment_geometry = sharp(self.environment_geometry)
        layer = self.force_layer
        if smoothing_factor != 1.0 and layer.smoothing > 0:
            sub = ContactForceLayer(
                layer.m, layer.n, layer.friction.tolist(), solver=layer.solver,
                smoothing=layer.smoothing * smoothing_factor,
                regularization=layer.regularization, cone_solver=layer.cone_solver,
                cone_solver_args=layer.cone_solver_args or None,
                max_iterations=layer.max_iterations, on_failure=layer.on_failure)
            sub.to(dtype=layer.friction.dtype, device=layer.friction.device)
            sub.whitener = layer.whitener
            new.force_layer = sub
        return new

    @torch.no_grad()
    def broad_phase(self, frame_poses: torch.Tensor, low, high) -> torch.Tensor:
        """(T, m_env) bool: the environment pieces that some object piece can come within
        the ``horizon`` of at each step of ``frame_poses (..., T, d)`` (any problem of the
        batch), for any ``xi`` in the box ``[low, high]``: the pieces :meth:`culled`
        keeps. Every piece where the horizon is infinite or the parameterization cannot
        bound its reach (it has no ``reach(low, high, points)``, as
        :class:`PlanarGraspOffset` has).

        Conservative: a smoothed piece's support about its centre is at most
        ``beta = n^(1/p)`` times its vertices' (eq. 4), so object piece ``i`` grown by
        ``s = 1 + horizon`` lies in the hull of the points ``c_i + s beta_i (v - c_i)``,
        and the parameterization's reach bounds where those can be over the box (balls
        about their places at the box's middle). A pair is dropped where it and the
        environment piece, grown likewise, are separated along one of 7 directions (the
        line between the centres and the 6 axes of the environment frame). Its gap then
        exceeds the horizon in the whole box, so it takes no force and no penalty."""
        frame_poses = as_tensor(frame_poses)
        check_float_tensor("frame_poses", frame_poses, last_dims=(self.sensor.frame_dim,),
                           min_ndim=2)
        T, n_env = frame_poses.shape[-2], len(self.environment_geometry)
        every = torch.ones(T, n_env, dtype=torch.bool)
        if self.horizon == float("inf") or not hasattr(self.parameterization, "reach"):
            return every
        low, high = _as_box_pair(low, high, self.num_parameters, self.dtype)
        from ..geometry.pose import quaternion_to_matrix

        s = 1.0 + self.horizon  # (float64 on the CPU: every piece of each body at once)
        f64 = torch.float64
        V_i, p_i, c_i, V, p, c = (t.cpu() for t in compiled_bodies(
            self.object_geometry, self.environment_geometry)[:6])
        n_i, n_j = (torch.tensor([pc.num_vertices for pc in compound.pieces], dtype=f64)
                    for compound in (self.object_geometry, self.environment_geometry))
        F = self.sensor.frame_pose(frame_poses.detach().to(self.dtype)).to(f64).cpu()
        F = F.reshape(-1, T, 1, 7)  # (problems, T, 1, 7)
        E = self.environment_pose.detach().to(f64).cpu()
        R_env = quaternion_to_matrix(E[3:])
        axes = torch.cat((R_env.T, -R_env.T))  # (6, 3) the environment frame's axes
        c_env = E[:3] + c @ R_env.T  # (m_env, 3) the pieces' centres in the world
        W = V @ R_env.T  # (m_env, n, 3) world-frame arms (zero-padded: exact for a support)
        reach_env = s * n_j ** (1.0 / p)  # (m_env,) the grown pieces' scale, s beta_j
        WT = W.transpose(-1, -2)
        # the object pieces, grown by s beta_i about their centres, in the holding frame
        grow = s * n_i ** (1.0 / p_i)  # (m_i,)
        points = (c_i.unsqueeze(-2) + grow.reshape(-1, 1, 1) * V_i).reshape(-1, 3)
        mid, r = self.parameterization.reach(low.to(f64), high.to(f64),
                                             points.to(self.environment_pose.device))
        mid, r = mid.to(f64).cpu().reshape(V_i.shape), r.to(f64).cpu().reshape(V_i.shape[:2])
        t_F = F[..., :3]  # (problems, T, 1, 3) and (problems, T, 3, 3) the frames' rotations'
        RT = quaternion_to_matrix(F[..., 3:]).squeeze(-3).transpose(-1, -2)  # transposes
        near = torch.zeros(T, n_env, dtype=torch.bool)
        for a in range(V_i.shape[0]):  # (one object piece at a time: (problems, T, m_env, 7))
            Q = t_F + mid[a] @ RT  # (problems, T, n_i, 3) the balls' centres
            o = t_F + c_i[a].unsqueeze(0) @ RT  # (problems, T, 1, 3)
            d = c_env - o  # (problems, T, m_env, 3)
            u_c = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-300)
            U = torch.cat((u_c.unsqueeze(-2), axes.expand(d.shape[:-1] + (6, 3))), -2)
            # the object piece's reach along each direction, and the environment piece's
            # least extent along it
            sup_i = ((U @ Q.transpose(-1, -2).unsqueeze(-3)) + r[a]).amax(-1)
            inf_j = (U @ c_env.unsqueeze(-1)).squeeze(-1) - reach_env.unsqueeze(-1) * (
                -(U @ WT)).amax(-1).clamp_min(0)
            near |= ~(sup_i < inf_j).any(-1).all(0)
        return near

    def culled(self, near) -> "ContactModel":
        """This model on the pairs ``near (T, m_env)`` (bool, per step, e.g. from
        :meth:`broad_phase`) says can touch: each step's pieces in ``m'`` slots
        (``m'`` the most at any step, the others filled with pieces that step drops, which
        take no force). It shares the bodies, the sensor, the parameterization and the
        terms, and takes data of exactly ``T`` steps. With friction that differs between
        pairs every step keeps the union of the steps' pieces. Remembered while the
        model's settings are unchanged, so that repeated estimates reuse it (and its
        compiled arguments)."""
        near = torch.as_tensor(near)
        n_env = len(self.environment_geometry)
        if near.dtype != torch.bool or near.ndim != 2 or near.shape[1] != n_env:
            raise ValueError(f"near must be a (T, {n_env}) bool tensor, got "
                             f"{tuple(near.shape)} {near.dtype}")
        if self.piece_map is not None:
            raise ValueError("this model is culled already: cull the model it came from")
        layer = self.force_layer
        mu = layer.friction
        if not bool((mu == mu[0]).all()):
            near = near.any(0, keepdim=True).expand(near.shape)
        # a step that can touch nothing keeps one piece (all of its pairs take no force)
        first = torch.zeros_like(near)
        first[:, 0] = True
        near = near | (~near.any(-1, keepdim=True) & first)
        slots = int(near.sum(-1).max())
        if slots == n_env:
            return self
        # each step: its kept pieces, then the first pieces it drops
        order = torch.argsort((~near).to(torch.int8), dim=-1, stable=True)
        piece_map = order[:, :slots].contiguous()
        uniform = bool((mu == mu[0]).all())
        key = (tuple(piece_map.flatten().tolist()), piece_map.shape, id(layer),
               layer.on_failure, layer.solver, layer.smoothing, layer.regularization,
               layer.max_iterations, layer.cone_solver, tuple(mu.tolist()), mu.dtype,
               mu.device)
        cache = _CULLED.setdefault(self, {})
        new = cache.get(key)
        if new is None:
            m_i = len(self.object_geometry)
            sub = ContactForceLayer(
                m_i * slots, layer.n, float(mu[0]) if uniform
                else mu.reshape(m_i, n_env)[:, piece_map[0]].flatten().tolist(),
                solver=layer.solver, smoothing=layer.smoothing,
                regularization=layer.regularization, cone_solver=layer.cone_solver,
                cone_solver_args=layer.cone_solver_args or None,
                max_iterations=layer.max_iterations, on_failure=layer.on_failure)
            sub.to(dtype=mu.dtype, device=mu.device)
            new = nn.Module.__new__(type(self))
            new.__dict__["_culled_layer"] = sub
            new.__dict__["_culled_map"] = piece_map
            cache.clear()  # one culled model per model at a time
            cache[key] = new
        return _follow(new, self)

    def check_data(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> None:
        """Validate ``frame_poses (..., T, d)`` and ``gamma (..., T, n)``.

        ``d`` is the sensor's ``frame_dim``: 7 for poses (force/torque sensor), the number
        of joints for a :class:`JointTorqueSensor`.
        """
        d = self.sensor.frame_dim
        check_float_tensor("frame_poses", frame_poses, last_dims=(d,), min_ndim=2)
        check_float_tensor("gamma", gamma, last_dims=(self.num_measurements,), min_ndim=2)
        check_same_dtype_device("frame_poses", frame_poses, gamma=gamma)
        if frame_poses.dtype != self.dtype:
            raise TypeError(f"frame_poses has dtype {frame_poses.dtype}, the geometry "
                            f"{self.dtype}")
        if frame_poses.shape[-2] != gamma.shape[-2]:
            raise ValueError(f"frame_poses has {frame_poses.shape[-2]} steps, gamma "
                             f"{gamma.shape[-2]}")
        self._check_steps(frame_poses)
        broadcast_batch(frame_poses=frame_poses.shape[:-2], gamma=gamma.shape[:-2])
        if d == 7:
            check_quaternions("frame_poses", frame_poses)

    def forward(self, xi: torch.Tensor, frame_poses: torch.Tensor, gamma: torch.Tensor, *,
                initial_normal: torch.Tensor | None = None,
                initial_forces: torch.Tensor | None = None) -> ModelOutput:
        """Evaluate the residuals (those of the contacts, then every term's).

        Args:
            xi: (..., n_xi) parameters; ``...`` broadcasts with the data's batch.
            frame_poses: (..., T, d) per-step data of the holding frame: its poses (d = 7),
                or joint angles for a :class:`JointTorqueSensor` (its ``frame_pose``
                gives the poses).
            gamma: (..., T, n) readings per step.
            initial_normal: optional (..., T, m_obj, m_env, 3) warm start of the contact
                features.
            initial_forces: optional (..., T, 3m) warm start of the force solve.
        """
        xi, frame_poses, gamma = as_tensor(xi), as_tensor(frame_poses), as_tensor(gamma)
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        self.check_data(frame_poses, gamma)
        out = self._contacts(xi, frame_poses, gamma, initial_normal, initial_forces)
        return self._with_terms(xi, out)[0]

    def path(self, X: torch.Tensor | None = None) -> tuple[str, str]:
        """``("compiled" | "torch", reason)``: the path of :meth:`linearize` (and of the
        values-only forward) on this model, for object poses ``X`` where given
        (:func:`torchgpe.backend.select`)."""
        if X is not None and (X.device.type != "cpu" or X.dtype != torch.float64):
            if self.backend == "compiled":
                raise ValueError(f"backend='compiled' cannot run this model: its inputs are "
                                 f"{X.dtype} on {X.device} (compiled: float64 on the CPU)")
            return "torch", f"the inputs are {X.dtype} on {X.device}"
        return select(self, backend=self.backend)

    def _check_steps(self, frame_poses) -> None:
        if self.piece_map is not None and frame_poses.shape[-2] != self.piece_map.shape[0]:
            raise ValueError(f"this culled model is for {self.piece_map.shape[0]} steps "
                             f"(its broad phase's), got frame_poses with "
                             f"{frame_poses.shape[-2]}")

    def _features(self, X, initial_normal=None):
        """The growth distances at object poses ``X (..., T, 7)``, ``(..., T, m_obj,
        m_env)``: of every pair, or of each step's slots in a culled model."""
        if self.piece_map is None:
            return growth_distance(self.object_geometry, X, self.environment_geometry,
                                   self.environment_pose, initial_normal=initial_normal)
        # the PyTorch path of a culled model: every pair, then each step's slots
        return _select_slots(growth_distance(self.object_geometry, X,
                                             self.environment_geometry,
                                             self.environment_pose), self.piece_map)

    def _features_tangent(self, X, dX, initial_normal=None):
        if self.piece_map is None:
            return growth_distance_tangent(self.object_geometry, X, dX,
                                           self.environment_geometry, self.environment_pose,
                                           initial_normal=initial_normal)
        feats, d_sigma, d_normal, d_point = growth_distance_tangent(
            self.object_geometry, X, dX, self.environment_geometry, self.environment_pose)
        idx = self.piece_map
        return (_select_slots(feats, idx), _gather_slots(d_sigma, idx, 1),
                _gather_slots(d_normal, idx, 2), _gather_slots(d_point, idx, 2))

    def contacts(self, xi: torch.Tensor, frame_poses: torch.Tensor):
        """The contact features at ``xi``, no readings needed: a
        :class:`~torchgpe.GrowthDistanceResult` shaped ``(..., T, m_obj, m_env)``
        (differentiable, as :func:`~torchgpe.growth_distance`).

        Args:
            xi: (..., n_xi) parameters.
            frame_poses: (..., T, d) per-step data of the holding frame (as :meth:`forward`).
        """
        xi, frame_poses = self.check_pose_data(xi, frame_poses)
        return self._features(self._object_poses(xi, frame_poses))

    def check_pose_data(self, xi, frame_poses):
        """``(xi, frame_poses)`` as tensors, checked: ``xi (..., n_xi)`` and ``frame_poses
        (..., T, d)`` finite, in the model's dtype, unit-normalisable quaternions for
        poses, and as many steps as a culled model takes."""
        xi, frame_poses = as_tensor(xi), as_tensor(frame_poses)
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        check_float_tensor("frame_poses", frame_poses, last_dims=(self.sensor.frame_dim,),
                           min_ndim=2)
        if frame_poses.dtype != self.dtype or xi.dtype != self.dtype:
            raise TypeError(f"xi and frame_poses must have the model's dtype {self.dtype}, "
                            f"got {xi.dtype} and {frame_poses.dtype}")
        if self.sensor.frame_dim == 7:
            check_quaternions("frame_poses", frame_poses)
        self._check_steps(frame_poses)
        return xi, frame_poses

    def gaps(self, xi: torch.Tensor, frame_poses: torch.Tensor) -> torch.Tensor:
        """(..., T, m) the gaps ``sigma - 1`` of every object/environment piece pair at
        ``xi`` (negative: penetrating), no readings needed; differentiable. Arguments as
        :meth:`contacts`."""
        feats = self.contacts(xi, frame_poses)
        return feats.gap.flatten(-2)

    def _with_terms(self, xi, out: ModelOutput, J: torch.Tensor | None = None):
        """``out`` (and ``J``) with every term's rows appended and the cost updated."""
        if not len(self.terms):
            return out, J
        lead = out.residual.shape[:-1]
        rows = [t.residual(xi).expand(lead + (t.num_rows,)) for t in self.terms]
        residual = torch.cat([out.residual] + rows, -1)
        out = out._replace(residual=residual,
                           cost=scale((residual * residual).sum(-1), 0.5))
        if J is not None:
            J = torch.cat([J] + [t.jacobian(xi).expand(lead + (t.num_rows, J.shape[-1]))
                                 for t in self.terms], -2)
        return out, J

    def _object_poses(self, xi, frame_poses) -> torch.Tensor:
        """(..., T, 7) the object's poses, ``frame_pose[t] o parameterization(xi)``."""
        T = frame_poses.shape[-2]
        return pose_compose(self.sensor.frame_pose(frame_poses), self.parameterization(
            xi).unsqueeze(-2).expand(torch.broadcast_shapes(
                xi.shape[:-1], frame_poses.shape[:-2]) + (T, 7)))

    def _contacts(self, xi, frame_poses, gamma, initial_normal, initial_forces) -> ModelOutput:
        X = self._object_poses(xi, frame_poses)
        if not _differentiable([X, gamma] + list(self.parameters()) + list(
                self.buffers())) and self.path(X)[0] == "compiled":
            # values only (inference, the particle filter): one call of the compiled model
            return _compiled_linearize(self, X, X.new_empty(X.shape[:-1] + (0, 7)),
                                       frame_poses, gamma, initial_normal, initial_forces)[0]
        feats, P, g, w, a3 = self._force_problem(X, frame_poses, gamma, initial_normal)
        lead, m = feats.sigma.shape[:-2], self.num_contacts  # (..., T)
        gap = feats.gap.reshape(lead + (m,))
        if initial_forces is not None and self.force_layer.solver == "native":
            f, info = self.force_layer(P, g, w, initial_forces=initial_forces, return_info=True)
        else:
            f, info = self.force_layer(P, g, w, return_info=True)
        pred = (P @ f.unsqueeze(-1)).squeeze(-1)
        if a3 is not None:  # the forces the readings see (none beyond the horizon)
            f = f * a3
        r_meas = (g - pred).flatten(-2)
        r_pen = scale(torch.relu(-gap).flatten(-2), self.k1 ** 0.5)
        residual = torch.cat((r_meas, r_pen), -1)
        if self.whitener is not None:
            pred = torch.linalg.solve_triangular(self.whitener, pred.unsqueeze(-1),
                                                 upper=False).squeeze(-1)
        conv = feats.converged.reshape(lead + (m,)).all(-1) & info.converged
        conv = conv.all(-1)
        return ModelOutput(residual, scale((residual * residual).sum(-1), 0.5), f, pred, gap,
                           feats.normal.reshape(lead + feats.normal.shape[-3:]), conv)

    def _force_problem(self, X, frame_poses, gamma, initial_normal=None, values_only=False):
        """The contact features at object poses ``X (..., T, 7)`` and the low-level problem
        they make: ``(features, P (..., T, n, 3m), gamma (..., T, n), w (..., T, m), a3)``,
        whitened where the model whitens, with ``P``'s columns weighted by the contacts'
        activity ``a3 (..., T, 3m)`` (None without a horizon). ``values_only``: ``P`` from
        the sensor's closed-form ``linearize`` (no tangents) where it has one."""
        feats = self._features(X, initial_normal)
        lead = feats.sigma.shape[:-2]  # (..., T)
        m = self.num_contacts
        gap = feats.gap.reshape(lead + (m,))
        normal = feats.normal.reshape(lead + (m, 3))
        point = feats.point.reshape(lead + (m, 3))
        frames = frame_poses.expand(lead + frame_poses.shape[-1:])
        # the environment pushes the object along -normal
        if values_only and hasattr(self.sensor, "linearize"):
            none = point.new_zeros(lead + (0, m, 3))
            P = self.sensor.linearize(point, -normal, frames, none, none)[0]
        else:
            P = self.sensor(point, -normal, frames)
        g = gamma.expand(lead + (self.num_measurements,))
        a3 = None
        if self.horizon < float("inf"):
            a3 = contact_activity(gap, self.horizon)[0].repeat_interleave(3, -1)
            P = P * a3.unsqueeze(-2)
        if self.whitener is not None:
            P = self.whitener @ P
            g = (self.whitener @ g.unsqueeze(-1)).squeeze(-1)
        return feats, P, g, scale(torch.relu(gap).square(), self.k2), a3

    @torch.no_grad()
    def force_dof(self, xi: torch.Tensor, frame_poses: torch.Tensor,
                  gamma: torch.Tensor) -> torch.Tensor:
        """(...) the degrees of freedom the force fits take from the readings at ``xi``,
        summed over the steps: ``sum_t trace(d (P_t f_t*) / d gamma_t)`` (3 per free
        contact, none at the apex, under 2 per sliding one;
        :meth:`ContactForceLayer.influence_trace`). The readings' residual variance at an
        estimate is ``||r_meas||^2 / (T n - n_xi - force_dof)``."""
        xi, frame_poses, gamma = as_tensor(xi), as_tensor(frame_poses), as_tensor(gamma)
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        self.check_data(frame_poses, gamma)
        _, P, g, w, _ = self._force_problem(self._object_poses(xi, frame_poses), frame_poses,
                                            gamma, values_only=True)
        layer = self.force_layer
        if layer.solver != "native":  # the same problem, differentiated natively
            layer = ContactForceLayer(layer.m, layer.n, layer.friction.tolist(),
                                      smoothing=layer.smoothing, covariance=None,
                                      regularization=layer.regularization, on_failure="flag")
            layer.whitener = self.force_layer.whitener
        return layer.influence_trace(P, g, w).sum(-1)

    def linearize(self, xi: torch.Tensor, frame_poses: torch.Tensor, gamma: torch.Tensor, *,
                  initial_normal: torch.Tensor | None = None,
                  initial_forces: torch.Tensor | None = None):
        """The residuals and their exact Jacobian ``J = dr/dxi`` (..., R, n_xi) in one pass.

        Values only (nothing is recorded for autograd). Forward mode along all ``n_xi``
        directions at once, with no dual numbers: the parameterization's and the sensor's
        closed-form ``linearize`` (forward-mode AD of the module where it has none), the
        growth distance's implicit tangents (:func:`growth_distance_tangent`) and the force
        layer's (:meth:`ContactForceLayer.linearize`, native backend). The Gauss-Newton
        estimator calls this once per iteration; :func:`model_jacobian` with
        ``method="forward-ad"`` is the reference it is tested against.

        Arguments as :meth:`forward`. Returns ``(ModelOutput, J)``.
        """
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        with torch.no_grad():
            out, J = self._linearize_contacts(xi.detach(), frame_poses, gamma, initial_normal,
                                              initial_forces)
            return self._with_terms(xi.detach(), out, J)

    def _linearize_contacts(self, xi, frame_poses, gamma, initial_normal, initial_forces):
        k = self.num_parameters
        with torch.no_grad():
            xi = xi.detach()
            if hasattr(self.parameterization, "linearize"):
                pose, dpose = self.parameterization.linearize(xi)
            else:
                pose, dpose = _forward_ad_tangents(
                    self.parameterization, [(xi, 1)],
                    [torch.eye(k, dtype=xi.dtype, device=xi.device).expand(xi.shape[:-1] + (k, k))],
                    k)
            T = frame_poses.shape[-2]
            poses = self.sensor.frame_pose(frame_poses)
            lead = torch.broadcast_shapes(xi.shape[:-1], frame_poses.shape[:-2])
            X, dX = pose_compose_tangent(poses.expand(lead + (T, 7)),
                                         pose.unsqueeze(-2).expand(lead + (T, 7)),
                                         dpose.unsqueeze(-3).expand(lead + (T, k, 7)))
            if self.path(X)[0] == "compiled":
                return _compiled_linearize(self, X, dX, frame_poses, gamma, initial_normal,
                                           initial_forces)
            feats, d_sigma, d_normal, d_point = self._features_tangent(X, dX, initial_normal)
            m = self.num_contacts
            lt = lead + (T,)
            gap = feats.gap.reshape(lt + (m,))
            normal = feats.normal.reshape(lt + (m, 3))
            point = feats.point.reshape(lt + (m, 3))
            d_gap = d_sigma.reshape(lt + (m, k)).transpose(-1, -2)  # (..., T, k, m)
            d_normal = d_normal.reshape(lt + (m, k, 3)).transpose(-3, -2)  # (..., T, k, m, 3)
            d_point = d_point.reshape(lt + (m, k, 3)).transpose(-3, -2)
            frames = frame_poses.expand(lt + frame_poses.shape[-1:])
            if hasattr(self.sensor, "linearize"):
                P, dP = self.sensor.linearize(point, -normal, frames, d_point, -d_normal)
            else:
                P, dP = _forward_ad_tangents(self.sensor, [(point, 2), (-normal, 2), (frames, 1)],
                                             [d_point, -d_normal, None], k)
            g = gamma.expand(lt + (self.num_measurements,))
            a3 = None
            if self.horizon < float("inf"):  # P A and its tangent dP A + P dA
                a, da = contact_activity(gap, self.horizon)
                a3 = a.repeat_interleave(3, -1)
                da3 = (da.unsqueeze(-2) * d_gap).repeat_interleave(3, -1)  # (..., T, k, 3m)
                dP = dP * a3[..., None, None, :] + P.unsqueeze(-3) * da3.unsqueeze(-2)
                P = P * a3.unsqueeze(-2)
            if self.whitener is not None:
                P, dP = self.whitener @ P, self.whitener @ dP
                g = (self.whitener @ g.unsqueeze(-1)).squeeze(-1)
            pos = torch.relu(gap)
            w = self.k2 * pos * pos
            dw = (2 * self.k2) * pos.unsqueeze(-2) * d_gap
            f, df, f_status = self.force_layer.linearize(
                P, g, w, dP, dw,
                initial_forces=None if initial_forces is None else initial_forces.expand(
                    lt + (3 * m,)))
            pred = (P @ f.unsqueeze(-1)).squeeze(-1)
            d_pred = (dP @ f[..., None, :, None]).squeeze(-1) + (df.unsqueeze(-2) @ P.unsqueeze(
                -3).transpose(-1, -2)).squeeze(-2)  # (..., T, k, n)
            sk1 = self.k1 ** 0.5
            residual = torch.cat(((g - pred).flatten(-2), (sk1 * torch.relu(-gap)).flatten(-2)), -1)
            d_pen = torch.where(gap.unsqueeze(-2) < 0, -sk1 * d_gap, torch.zeros_like(d_gap))
            J = torch.cat((-d_pred.transpose(-1, -2).flatten(-3, -2),
                           d_pen.transpose(-1, -2).flatten(-3, -2)), -2)
            if self.whitener is not None:
                pred = torch.linalg.solve_triangular(self.whitener, pred.unsqueeze(-1),
                                                     upper=False).squeeze(-1)
            conv = (feats.converged.reshape(lt + (m,)).all(-1)
                    & (f_status == int(SolverStatus.CONVERGED))).all(-1)
            if a3 is not None:
                f = f * a3
            out = ModelOutput(residual, 0.5 * (residual * residual).sum(-1), f, pred, gap,
                              feats.normal.reshape(lt + feats.normal.shape[-3:]), conv)
        return out, J


def _is_convex(mesh) -> bool:
    """Whether a mesh is its own convex hull (to within 1e-6 of its size in volume)."""
    try:
        hull = mesh.convex_hull
        return bool(mesh.is_watertight) and abs(hull.volume - mesh.volume) <= 1e-6 * hull.volume
    except Exception:  # noqa: BLE001 - a degenerate mesh is decomposed (and checked) instead
        return False


def _floor(size: float, dtype) -> SupportGeometry:
    """The plane z = 0 as a cube of side ``size`` below it, fitted at p = 300, its smoothed
    top face at z = 0."""
    if not (isinstance(size, (int, float)) and 0 < size < float("inf")):
        raise ValueError(f"floor_size must be a finite number > 0, got {size!r}")
    h = 0.5 * float(size)
    box = torch.tensor([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)],
                       dtype=dtype)
    cube = SupportGeometry.fit_polytope(box, 300.0)
    top = float(cube.support(torch.tensor([0.0, 0.0, 1.0], dtype=dtype)))
    return SupportGeometry(cube.vertices - torch.tensor([0.0, 0.0, top], dtype=dtype), 300.0)


def _gather_slots(t: torch.Tensor, piece_map: torch.Tensor, tail: int) -> torch.Tensor:
    """``t (..., T, m_obj, m_env, *tail)`` at each step's slots ``piece_map (T, m')``."""
    T, slots = piece_map.shape
    env_dim = t.ndim - 1 - tail
    shape = (T, 1, slots) + (1,) * tail
    idx = piece_map.to(t.device).reshape(shape).expand(
        t.shape[:env_dim] + (slots,) + t.shape[env_dim + 1:])
    return t.gather(env_dim, idx)


def _select_slots(feats, piece_map: torch.Tensor):
    """A growth-distance result of every pair at each step's slots (:meth:`culled`)."""
    from dataclasses import fields, replace

    return replace(feats, **{f.name: _gather_slots(getattr(feats, f.name), piece_map,
                                                   getattr(feats, f.name).ndim
                                                   - feats.sigma.ndim)
                             for f in fields(feats)})


def _as_box_pair(low, high, n: int, dtype):
    low, high = as_tensor(low), as_tensor(high)
    for name, t in (("low", low), ("high", high)):
        if not torch.is_tensor(t) or t.shape != (n,) or not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be {n} finite numbers (a box on xi), got "
                             f"{t if not torch.is_tensor(t) else tuple(t.shape)}")
    if not bool((high >= low).all()):
        raise ValueError("the box must have high >= low")
    return low.detach().to(dtype), high.detach().to(dtype)


def grown_within(inner: ContactModel, outer: ContactModel) -> bool:
    """Whether every body of ``inner``, grown as :meth:`ContactModel.broad_phase` grows it
    (``n^(1/p)`` times its vertices about its centre), lies in ``outer``'s: the same
    pieces about the same centres, each vertex set a scaling ``r`` of ``outer``'s with
    ``n^(1/p_inner) r <= n^(1/p_outer)``, with the same parameterization, sensor and
    environment pose and a horizon no larger. Then ``outer``'s broad phase keeps every pair
    ``inner`` can touch (as for a sharpened model of ``outer``'s polytope fits, whose
    ``k^(1/(2p))`` scaling grows less than ``n^(1/p)`` shrinks)."""
    if inner.parameterization is not outer.parameterization or inner.sensor is not \
            outer.sensor or inner.horizon > outer.horizon:
        return False  # (the reach and the frames: the same ones)
    if not torch.equal(inner.environment_pose, outer.environment_pose):
        return False
    for a_c, b_c in ((inner.object_geometry, outer.object_geometry),
                     (inner.environment_geometry, outer.environment_geometry)):
        if len(a_c) != len(b_c):
            return False
        for a, b in zip(a_c.pieces, b_c.pieces):
            if a.num_vertices != b.num_vertices or not torch.equal(a.center.detach(),
                                                                   b.center.detach()):
                return False
            da, db = a.centered_vertices.detach(), b.centered_vertices.detach()
            r = float(da.norm() / db.norm().clamp_min(1e-300))
            if not torch.allclose(da, r * db, rtol=1e-12, atol=0.0):
                return False
            n = float(a.num_vertices)
            if n ** (1.0 / float(a.p.detach())) * r > n ** (1.0 / float(b.p.detach())) * (
                    1 + 1e-12):
                return False
    return True


#: model -> {settings: its culled model}; weakly keyed
_CULLED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _follow(culled: "ContactModel", live: "ContactModel") -> "ContactModel":
    """``culled`` (one object per live model and piece map, so that what is remembered per
    model, as the compiled arguments, is reused) made the live model's view again: every
    attribute, body, buffer, sensor and parameterization as ``live`` holds them now, with
    the culled force layer and piece map (:meth:`ContactModel.culled`)."""
    sub, piece_map = culled.__dict__["_culled_layer"], culled.__dict__["_culled_map"]
    state = dict(live.__dict__)
    state["_modules"] = dict(live._modules, force_layer=sub)
    state["_buffers"] = dict(live._buffers)
    state["_parameters"] = dict(live._parameters)
    state["_culled_layer"], state["_culled_map"] = sub, piece_map
    state["piece_map"] = piece_map
    state["num_contacts"] = sub.m
    culled.__dict__.update(state)  # one C call: a thread using it sees old or new
    layer = live.force_layer
    sub.whitener = layer.whitener
    return culled


def _same_values(saved: list[torch.Tensor], tensors: list[torch.Tensor]) -> bool:
    """Whether ``tensors`` hold exactly the values of the copies ``saved`` (a NaN never
    compares equal, so it is never taken for a hit)."""
    return len(saved) == len(tensors) and all(
        torch.equal(a, b) for a, b in zip(saved, tensors))  # (False on another shape)


def _sources(model: ContactModel) -> list[torch.Tensor]:
    """The tensors :func:`compiled_model` reads besides the bodies."""
    tensors = [model.environment_pose, model.force_layer.friction]
    if model.whitener is not None:
        tensors.append(model.whitener)
    if model.piece_map is not None:
        tensors.append(model.piece_map)
    return tensors


def _numbers(model: ContactModel) -> tuple:
    layer = model.force_layer
    return (model.k1, model.k2, model.horizon, layer.regularization, layer.smoothing,
            layer.max_iterations, model.num_measurements)


#: model -> (copies of the source tensors, numbers, bodies, CompiledModel); and the
#: environment compound -> object compound -> (copies of both bodies' tensors, their
#: compiled form); weakly keyed, so that nothing of it reaches a model's pickle or copy
_COMPILED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_BODIES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()

#: what was checked or decided in the current call scope (:func:`one_call`), each entry
#: with the objects it is for: id(model) -> (model, CompiledModel), (id(object),
#: id(environment)) -> (object, environment, bodies), the estimators' entries; None
#: outside one
_CHECKED: contextvars.ContextVar = contextvars.ContextVar("torchgpe_checked", default=None)


@contextlib.contextmanager
def one_call():
    """A scope in which no model changes (one estimate: nothing but the estimator runs
    meanwhile): :func:`compiled_model` compares a model's values once in it, at its first
    call, instead of at every call, and an estimator decides its path and builds its
    stage models once. Nested scopes share the outer one."""
    if _CHECKED.get() is not None:
        yield
        return
    token = _CHECKED.set({})
    try:
        yield
    finally:
        _CHECKED.reset(token)


def _in_scope(key, owners: tuple):
    """What the current :func:`one_call` scope holds under ``key`` for exactly the objects
    ``owners``, else None."""
    checked = _CHECKED.get()
    hit = None if checked is None else checked.get(key)
    if hit is not None and all(a is b for a, b in zip(hit, owners)):
        return hit[-1]
    return None


def _keep_in_scope(key, owners: tuple, value):
    """``value``, kept in the current :func:`one_call` scope (if any) under ``key`` with
    its ``owners`` (held, so that their ids are not reused meanwhile)."""
    checked = _CHECKED.get()
    if checked is not None:
        checked[key] = owners + (value,)
    return value


def compiled_bodies(obj, env) -> tuple:
    """``(V_i, p_i, c_i, V_j, p_j, c_j, scale)``: the object's and the environment's
    pieces as the compiled kernels take them (float64, checked; ``scale`` the largest
    vertex coordinate), remembered per pair of compounds while their values are unchanged
    (compared at each call, or once per :func:`one_call` scope). A model's culled forms,
    which keep its bodies, share them."""
    key = (id(obj), id(env))
    hit = _in_scope(key, (obj, env))
    if hit is not None:
        return hit
    tensors = [t for compound in (obj, env) for pc in compound.pieces
               for t in (pc.vertices, pc.p, pc.center)]
    per_object = _BODIES.setdefault(env, weakref.WeakKeyDictionary())
    cached = per_object.get(obj)
    with torch.no_grad():
        if cached is not None and _same_values(cached[0], tensors):
            built = cached[1]
        else:
            from ..contact.growth_distance import _pieces

            # (the bodies' checks, with their messages)
            V_i, p_i, c_i, _ = _pieces("object_geometry", obj)
            V_j, p_j, c_j, _ = _pieces("environment_geometry", env)
            built = tuple(t.detach().to(torch.float64)
                          for t in (V_i, p_i, c_i, V_j, p_j, c_j))
            built += (torch.maximum(built[0].abs().amax(), built[3].abs().amax()),)
            per_object[obj] = ([t.detach().clone() for t in tensors], built)
    return _keep_in_scope(key, (obj, env), built)


def compiled_model(model: ContactModel):
    """The model's bodies, force layer and penalties as the compiled kernels take them
    (:class:`torchgpe.ops.model.CompiledModel`: float64 tensors and named settings).

    Remembered while the values it comes from are unchanged: building it (the pieces
    stacked, checked and converted) costs about ten times comparing them. The key is
    the values themselves (copies of every source tensor, compared at each call, or once
    per :func:`one_call` scope), not the tensors' identity and version counters, which
    edits through ``.data``, a numpy view or ``vector_to_parameters`` bypass, and which a
    deep copy can match. The bodies are remembered apart (:func:`compiled_bodies`), so
    that a culled model costs little more than its piece map."""
    hit = _in_scope(id(model), (model,))
    if hit is not None:
        return hit
    bodies = compiled_bodies(model.object_geometry, model.environment_geometry)
    tensors, numbers = _sources(model), _numbers(model)
    cached = _COMPILED.get(model)
    with torch.no_grad():
        if (cached is not None and cached[1] == numbers and cached[2] is bodies
                and _same_values(cached[0], tensors)):
            built = cached[3]
        else:
            built = _build_compiled_model(model, bodies)
            _COMPILED[model] = ([t.detach().clone() for t in tensors], numbers, bodies, built)
    return _keep_in_scope(id(model), (model,), built)


def _build_compiled_model(model: ContactModel, bodies: tuple):
    from .._validation import tolerance
    from ..contact.growth_distance import _params
    from ..forces._native import _EXACT_TAU, _TOLERANCES, _WARM_BUDGET
    from ..ops.model import CompiledModel

    f64 = torch.float64
    layer = model.force_layer
    V_i, p_i, c_i, V_j, p_j, c_j, scale = bodies
    with torch.no_grad():  # (the friction's checks, with their messages)
        return CompiledModel(
            V_i, p_i, c_i, model.environment_pose.to(f64), V_j, p_j, c_j, model.piece_map,
            None if model.whitener is None else model.whitener.to(f64),
            layer.cone_inverse().to(f64), model.num_measurements,
            float((tolerance(f64, "degenerate") * scale) ** 2), layer.regularization,
            layer.smoothing, 0.0 if layer.smoothing > 0 else _EXACT_TAU, layer.max_iterations,
            _WARM_BUDGET, model.k1, model.k2, model.horizon,
            _params(f64, 50, tolerance(f64, "residual")), _TOLERANCES)


def compiled_steps(model: ContactModel, frames: torch.Tensor, gamma: torch.Tensor, N: int):
    """The :class:`torchgpe.ops.model.Steps` of ``N`` steps of data ``frames (..., d)``,
    ``gamma (..., n)`` (both expanded to the same leading shape): the sensor's wrench
    pose, readout and feature pose (its :meth:`~torchgpe.estimation.WrenchReadout.readout`)."""
    from ..ops.model import Steps

    f64 = torch.float64
    n = model.num_measurements
    S, A, Phi = model.sensor.readout(frames)
    lead = frames.shape[:-1]
    for name, t, tail in (("wrench pose", S, (7,)), ("readout matrix", A, (n, 6)),
                          ("feature pose", Phi, (7,))):
        if t is not None and tuple(t.shape) != tuple(lead) + tail:
            raise ValueError(f"the sensor's {name} has shape {tuple(t.shape)}, expected "
                             f"{tuple(lead) + tail} ({n} readings per step, steps "
                             f"{tuple(lead)})")
    return Steps(S.reshape(N, 7).to(f64), None if A is None else A.reshape(N, n, 6).to(f64),
                 None if Phi is None else Phi.reshape(N, 7).to(f64),
                 gamma.reshape(N, n).to(f64))


def _compiled_linearize(model: ContactModel, X, dX, frame_poses, gamma, initial_normal,
                        initial_forces):
    """:meth:`ContactModel.linearize` from the object poses ``X (..., T, 7)`` and their
    tangents ``dX (..., T, k, 7)`` in one call of the compiled model
    (``torchgpe::model_linearize``)."""
    from ..contact.growth_distance import _initial_normals
    from ..forces._native import ForceSolveError
    from ..ops.model import model_linearize

    f64 = torch.float64
    lt = X.shape[:-1]  # (..., T)
    lead, T, k = lt[:-1], lt[-1], dX.shape[-2]
    E = 1
    for d in lead:
        E *= d
    N = E * T
    a = compiled_model(model)
    m_i, m_j = a.num_slots
    m, n = m_i * m_j, model.num_measurements
    x0 = None
    if initial_normal is not None:
        x0 = _initial_normals(initial_normal, lt + (m_i, m_j), N * m, f64)
    frames = frame_poses.expand(lt + frame_poses.shape[-1:])
    steps = compiled_steps(model, frames, gamma.expand(lt + (n,)), N)
    f0 = None
    if initial_forces is not None:
        f0 = initial_forces.expand(lt + (3 * m,)).reshape(N, 3 * m).to(f64)
    residual, J, forces, pred, gaps, normals, gd_status, f_status = model_linearize(
        a, steps, X.reshape(N, 7), dX.reshape(N, k, 7), x0, f0, E, T)
    R = T * (n + m)
    f_ok = f_status == int(SolverStatus.CONVERGED)
    if layer_raises(model) and not bool(f_ok.all()):
        raise ForceSolveError(f"the native force solve did not converge (or its sensitivity "
                              f"system is singular) for {int((~f_ok).sum())} of {N} problems")
    conv = ((gd_status == int(SolverStatus.CONVERGED)).reshape(lt + (m,)).all(-1)
            & f_ok.reshape(lt)).reshape(lead + (T,)).all(-1)
    out = compiled_output(model, residual.reshape(lead + (R,)), forces.reshape(lt + (3 * m,)),
                          pred.reshape(lt + (n,)), gaps.reshape(lt + (m,)),
                          normals.reshape(lt + (m_i, m_j, 3)), conv)
    return out, J.reshape(lead + (R, k))


def layer_raises(model) -> bool:
    """Whether the model's force layer raises on a failed solve (else it flags it)."""
    return model.force_layer.on_failure == "raise"


def compiled_output(model, residual, forces, pred, gaps, normals, conv) -> ModelOutput:
    """A :class:`ModelOutput` from the compiled kernels' arrays (predictions whitened)."""
    if model.whitener is not None:
        pred = torch.linalg.solve_triangular(model.whitener.to(pred.dtype), pred.unsqueeze(-1),
                                             upper=False).squeeze(-1)
    return ModelOutput(residual, 0.5 * (residual * residual).sum(-1), forces, pred, gaps,
                       normals, conv)

