"""The contact particle filter (Manuelli & Tedrake, IROS 2016): the baseline of external
contact localisation.

It localises one contact point on a robot link from the joint torques ``tau = J_c^T f``.
Particles are points on the link's surface; each is scored by the friction-cone QP that
best explains the torques with a force at that point, pushing into the surface,

    r(c) = min_f ||tau - J_c(q)^T f||^2   s.t.   f in the cone of mu about -n(c),

and weighted ``exp(-r / (2 sigma^2))``. Rounds of resampling move the particles over the
surface (a Gaussian step on their normal direction, halved every round). The best
particle over all rounds is the contact point, hence one constraint on the touched object:
the point lies on the object's surface (:func:`fit_planar_pose_to_points`).

Here the link's surface is a smooth convex body (:class:`~torchgpe.geometry.SupportGeometry`),
so a particle is a unit direction ``d``: its point is the support point ``s(d)`` and its
outward normal is ``d`` itself, which keeps every particle exactly on the surface.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, check_int
from ..forces.layer import ContactForceLayer
from ..geometry.pose import pose_apply, quaternion_to_matrix
from ..geometry.support_geometry import fibonacci_sphere
from ..estimation.sensors import JointTorqueSensor

__all__ = ["ContactParticleFilter", "ContactPointEstimate", "fit_planar_pose_to_points"]


class ContactPointEstimate(NamedTuple):
    """One contact per problem, shaped ``batch (...)``.

    Attributes:
        point: (..., 3) contact point (world).
        normal: (..., 3) the link's outward surface normal there (world).
        force: (..., 3) the contact force on the link (world).
        residual: (...) ``||tau - J_c^T f||^2`` of the best particle.
        status: (...) int64 :class:`~torchgpe.SolverStatus`: ``CONVERGED``, or
            ``DEGENERATE`` where the torques are within their noise (``||tau||^2 <= N
            noise_std^2``: no contact to localise; point and normal are then meaningless),
            or ``NUMERICAL_FAILURE`` where no particle's force solve converged.
    """

    point: torch.Tensor
    normal: torch.Tensor
    force: torch.Tensor
    residual: torch.Tensor
    status: torch.Tensor


def _problem_streams(generator, *data: torch.Tensor) -> list[torch.Generator]:
    """One generator per problem (rows of ``data (B, ...)``), seeded by one draw of
    ``generator`` and the problem's own values: a problem gets the same draws wherever it
    sits in a batch, and alone."""
    import hashlib

    base = int(torch.randint(0, 2 ** 62, (), generator=generator))
    rows = [torch.cat([t[b].detach().reshape(-1).to(torch.float64).cpu() for t in data])
            for b in range(data[0].shape[0])]
    streams = []
    for row in rows:
        digest = hashlib.blake2b(row.numpy().tobytes() + base.to_bytes(8, "little"),
                                 digest_size=8).digest()
        streams.append(torch.Generator().manual_seed(int.from_bytes(digest, "little") >> 1))
    return streams


class ContactParticleFilter(nn.Module):
    """Contact-point localisation on ``link`` from joint torques (see the module docstring).

    Args:
        chain: a ``pytorch_kinematics.SerialChain`` (float64).
        link: the link that is touched.
        surface: its convex geometry (:class:`~torchgpe.geometry.SupportGeometry`) in the
            frame ``surface_pose`` (7,) of the link (default identity).
        friction: ``mu`` of the contact.
        noise_std: the torque noise (N m) in the particle weights.
        num_particles: particles per round (the first round: nearly uniform directions).
        num_rounds: resampling rounds after the first.
        step: the first round's Gaussian step on the directions (radians), halved every
            round.
    """

    def __init__(self, chain, link: str, surface, *, surface_pose: torch.Tensor | None = None,
                 friction: float = 0.5, noise_std: float = 0.05, num_particles: int = 400,
                 num_rounds: int = 4, step: float = 0.3):
        super().__init__()
        self.torques = JointTorqueSensor(chain, link)
        self.surface = surface
        dtype = surface.vertices.dtype
        if surface_pose is None:
            surface_pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=dtype)
        surface_pose = as_tensor(surface_pose)
        check_float_tensor("surface_pose", surface_pose, last_dims=(7,))
        self.register_buffer("surface_pose", surface_pose.detach().clone())
        if not (noise_std > 0 and step > 0 and friction > 0):
            raise ValueError("noise_std, step and friction must be positive")
        check_int("num_particles", num_particles, 2)
        check_int("num_rounds", num_rounds, 0)
        self.noise_std, self.step = float(noise_std), float(step)
        self.num_particles, self.num_rounds = int(num_particles), int(num_rounds)
        self.layer = ContactForceLayer(1, self.torques.frame_dim, friction, on_failure="flag")

    def _score(self, d, q, tau):
        """Residuals (B, M), points and normals (B, M, 3) world, forces (B, M, 3) world, of
        directions ``d (B, M, 3)``."""
        B, M = d.shape[:2]
        link = self.torques.frame_pose(q)  # (B, 7)
        with torch.no_grad():
            s_local = self.surface.support_point(d)  # (B, M, 3) surface frame
        sp = self.surface_pose.to(d.dtype)
        R_s = quaternion_to_matrix(sp[3:])
        in_link = pose_apply(sp, s_local)
        point = pose_apply(link.unsqueeze(-2), in_link)
        R = quaternion_to_matrix(link[:, 3:]).unsqueeze(-3)
        normal = (R @ (R_s @ d.unsqueeze(-1))).squeeze(-1)
        qq = q.unsqueeze(-2).expand(B, M, q.shape[-1])
        P = self.torques(point.unsqueeze(-2), -normal.unsqueeze(-2), qq)  # (B, M, N, 3)
        g = tau.unsqueeze(-2).expand(B, M, tau.shape[-1])
        f, info = self.layer(P, g, torch.zeros(B, M, 1, dtype=d.dtype), return_info=True)
        r = (g - (P @ f.unsqueeze(-1)).squeeze(-1)).pow(2).sum(-1)
        r = torch.where(info.status == 0, r, torch.full_like(r, float("inf")))
        from ..forces.maps import contact_frame

        force = (contact_frame(-normal) @ f.unsqueeze(-1)).squeeze(-1)
        return r, point, normal, force

    @torch.no_grad()
    def forward(self, q: torch.Tensor, tau: torch.Tensor,
                generator: torch.Generator | None = None) -> ContactPointEstimate:
        """Localise one contact per problem from ``q (..., N)`` and ``tau (..., N)``.

        Each problem draws from its own stream (seeded by ``generator`` and its data), so
        its estimate does not depend on the rest of the batch."""
        from .._status import SolverStatus
        from .._validation import broadcast_batch, check_same_dtype_device

        N = self.torques.frame_dim
        check_float_tensor("q", q, last_dims=(N,))
        check_float_tensor("tau", tau, last_dims=(N,))
        check_same_dtype_device("q", q, tau=tau)
        batch = broadcast_batch(q=q.shape[:-1], tau=tau.shape[:-1])
        qf = q.expand(batch + (N,)).reshape(-1, N)
        tf = tau.expand(batch + (N,)).reshape(-1, N)
        B, M, dtype = qf.shape[0], self.num_particles, qf.dtype
        if B == 0:  # an empty batch: empty results
            empty = qf.new_zeros(batch + (3,))
            return ContactPointEstimate(empty, empty, empty, qf.new_zeros(batch),
                                        torch.zeros(batch, dtype=torch.int64))
        streams = _problem_streams(generator, qf, tf)
        d = fibonacci_sphere(M, dtype=dtype).expand(B, M, 3).clone()
        best = None
        step = self.step
        for rnd in range(self.num_rounds + 1):
            r, point, normal, force = self._score(d, qf, tf)
            k = r.argmin(-1)
            pick = (torch.arange(B), k)
            cand = (r[pick], point[pick], normal[pick], force[pick])
            if best is None:
                best = cand
            else:
                better = cand[0] < best[0]
                best = tuple(torch.where(better.reshape((B,) + (1,) * (c.ndim - 1)), c, b)
                             for c, b in zip(cand, best))
            if rnd == self.num_rounds:
                break
            # importance resampling, then a Gaussian step on the directions
            logw = -(r - r.amin(-1, keepdim=True)) / (2 * self.noise_std ** 2)
            w = torch.exp(torch.where(torch.isfinite(logw), logw, torch.full_like(logw, -1e30)))
            idx = torch.stack([torch.multinomial(w[b] / w[b].sum(), M, replacement=True,
                                                 generator=streams[b]) for b in range(B)])
            d = torch.gather(d, 1, idx.unsqueeze(-1).expand(B, M, 3))
            noise = torch.stack([torch.randn((M, 3), generator=streams[b], dtype=dtype)
                                 for b in range(B)])
            d = torch.nn.functional.normalize(d + step * noise, dim=-1)
            step *= 0.5
        res, point, normal, force = best
        quiet = tf.pow(2).sum(-1) <= N * self.noise_std ** 2
        status = torch.where(~torch.isfinite(res), int(SolverStatus.NUMERICAL_FAILURE),
                             torch.where(quiet, int(SolverStatus.DEGENERATE),
                                         int(SolverStatus.CONVERGED)))
        shape = batch + (3,)
        return ContactPointEstimate(point.reshape(shape), normal.reshape(shape),
                                    force.reshape(shape), res.reshape(batch),
                                    status.reshape(batch))


def fit_planar_pose_to_points(points: torch.Tensor, geometry, parameterization,
                              prior_std: torch.Tensor, *, point_std: float = 2e-3,
                              iterations: int = 50, starts: torch.Tensor | None = None,
                              bounds=None):
    """Planar pose ``xi`` that puts contact ``points (B, k, 3)`` (world) on the surface of
    ``geometry`` posed by ``parameterization(xi)``: least squares of the points' distances
    from it (``(sigma - 1)`` of a growth distance, times the body's size) over
    ``point_std`` (m), plus a Gaussian prior ``||xi / prior_std||^2`` (which decides what
    ``k`` points leave open).

    LM from each of ``starts (S, n_xi)`` (default: zero), the best kept, with a
    central-difference Jacobian, projected onto ``bounds`` ``(low, high)`` if given.
    Returns ``xi (B, n_xi)``.
    """
    from ..contact import growth_distance
    from ..geometry import SupportGeometry

    points = points.detach()
    B, k, _ = points.shape
    dtype = points.dtype
    n = int(prior_std.numel())
    starts = torch.zeros(1, n, dtype=dtype) if starts is None else starts.to(dtype)
    S = starts.shape[0]
    size = float(geometry.centered_vertices.norm(dim=-1).max())
    dot = SupportGeometry.box(torch.full((3,), 1e-6, dtype=dtype), p=4.0)  # a point probe

    def residual(xi):  # (..., n) -> (..., k + n)
        pose = parameterization(xi).unsqueeze(-2).expand(xi.shape[:-1] + (k, 7))
        pts = points.reshape((B,) + (1,) * (xi.ndim - 2) + (k, 3)).expand(
            xi.shape[:-1] + (k, 3))
        probe = torch.cat((pts, torch.zeros_like(pts[..., :1]).expand(pts.shape[:-1] + (1,))
                           + torch.tensor([1.0, 0, 0, 0], dtype=dtype)), -1)
        r = growth_distance(geometry, pose, dot, probe)
        return torch.cat(((r.sigma - 1) * (size / point_std), xi / prior_std.to(dtype)), -1)

    xi = starts.unsqueeze(0).expand(B, S, n).clone()
    lam = torch.full((B, S), 1e-2, dtype=dtype)
    for _ in range(iterations):
        r = residual(xi)
        h = 1e-6
        J = torch.stack([(residual(xi + h * e) - residual(xi - h * e)) / (2 * h)
                         for e in torch.eye(n, dtype=dtype)], -1)  # central differences
        JtJ = J.transpose(-1, -2) @ J
        g = (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
        eye = torch.eye(n, dtype=dtype)
        step = -torch.linalg.solve(JtJ + lam[..., None, None] * (
            torch.diagonal(JtJ, dim1=-2, dim2=-1).unsqueeze(-1) * eye + 1e-12 * eye),
            g.unsqueeze(-1)).squeeze(-1)
        new = xi + step
        if bounds is not None:
            new = torch.maximum(torch.minimum(new, bounds[1].to(dtype)), bounds[0].to(dtype))
        better = residual(new).pow(2).sum(-1) < r.pow(2).sum(-1)
        xi = torch.where(better.unsqueeze(-1), new, xi)
        lam = torch.where(better, lam * 0.3, lam * 10).clamp(1e-9, 1e9)
    cost = residual(xi).pow(2).sum(-1)
    return xi[torch.arange(B), cost.argmin(-1)]
