"""Convex bodies given by a prescribed support function (paper Sec. III-A/B)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import nn

from .._validation import (all_true, broadcast_batch, check_float_tensor, check_int,
                           check_same_dtype_device)
from ._support import support_terms
from .pose import quaternion_to_matrix

__all__ = ["SupportGeometry", "SupportCompound", "fibonacci_sphere"]


def _as_float_tensor(name: str, value, dtype=None) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        t = value
    else:
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiu":
            raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
        t = torch.as_tensor(arr, dtype=dtype or torch.float64)
    return t


def _distinct_rows(vertices: torch.Tensor) -> torch.Tensor:
    """``vertices`` without repeated rows, in their first-seen order. A repeated vertex
    counts twice in eq. 4 (it scales that vertex's support by ``2^(1/p)``) and in a
    centroid, so padded or duplicated inputs are reduced to the distinct points."""
    v = vertices.detach()
    _, inverse = torch.unique(v, dim=0, return_inverse=True)
    if int(inverse.max()) + 1 == v.shape[0]:
        return vertices
    first = torch.full((int(inverse.max()) + 1,), v.shape[0], dtype=torch.int64)
    first = first.scatter_reduce(0, inverse, torch.arange(v.shape[0]), reduce="amin")
    return vertices[first.sort().values]


def _interior_margin(vertices: np.ndarray, center: np.ndarray) -> float:
    """Signed distance from ``center`` to the boundary of the hull (positive inside)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(vertices)
    except (QhullError, ValueError) as err:
        raise ValueError(
            "vertices must span a 3-D convex hull (they are coplanar, collinear or too few): "
            f"{str(err).splitlines()[0] if str(err) else err}") from None
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    return float(-(normals @ center + offsets).max())


def _hull_width(vertices: np.ndarray) -> float:
    """The hull's least extent along its facets' normals (at least its width): about 0
    for a flat sheet."""
    from scipy.spatial import ConvexHull

    normals = ConvexHull(vertices).equations[:, :3]
    heights = vertices @ normals.T  # (n, facets)
    return float((heights.max(0) - heights.min(0)).min())


def _facets(v: np.ndarray) -> np.ndarray:
    """(facets, 4) the hull's facet planes ``n . x + b <= 0`` inside, ``n`` unit."""
    from scipy.spatial import ConvexHull

    return ConvexHull(v).equations


def _max_facet_vertices(v: np.ndarray, facets: np.ndarray | None = None) -> int:
    """The most vertices of ``v`` on one facet plane of their hull (``facets``, default
    :func:`_facets` of ``v``)."""
    tol = 1e-9 * (1 + np.abs(v).max())
    facets = _facets(v) if facets is None else facets
    return max(int((np.abs(v @ eq[:3] + eq[3]) <= tol).sum()) for eq in facets)


def _gauge(eq: np.ndarray, c: np.ndarray, points: np.ndarray) -> float:
    """The smallest ``g >= 1`` with ``points`` inside ``c + g (hull - c)``, the hull given
    by its facet planes ``eq`` (:func:`_facets`)."""
    depth = -(eq[:, :3] @ c + eq[:, 3])  # > 0: c is inside
    ratio = ((points - c) @ eq[:, :3].T) / depth
    return max(1.0, float(ratio.max()))


def _eq4(V: np.ndarray, D: np.ndarray, p: float) -> np.ndarray:
    """Eq. 4 of vertices ``V (n, 3)`` along unit directions ``D (k, 3)``, stably."""
    a = np.maximum(D @ V.T, 0.0)  # (k, n)
    top = a.max(1, keepdims=True)
    safe = np.where(top > 0, top, 1.0)
    return top[:, 0] * ((a / safe) ** p).sum(1) ** (1.0 / p)


def _cube_cells(level: int) -> np.ndarray:
    """(6 4^level, 5) cells of the cube's faces, as rows (face, u0, u1, v0, v1)."""
    k = 2 ** level
    edges = np.linspace(-1.0, 1.0, k + 1)
    u0, v0 = np.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    u1, v1 = np.meshgrid(edges[1:], edges[1:], indexing="ij")
    one = np.stack((u0.ravel(), u1.ravel(), v0.ravel(), v1.ravel()), 1)
    return np.concatenate([np.concatenate((np.full((len(one), 1), f), one), 1)
                           for f in range(6)])


def _cell_corners(cells: np.ndarray) -> np.ndarray:
    """(k, 4, 3) corner points of each cell on its cube face (not normalised)."""
    face = cells[:, 0].astype(int)
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    out = np.empty((len(cells), 4, 3))
    rows = np.arange(len(cells))
    for j, (cu, cv) in enumerate(((1, 3), (1, 4), (2, 3), (2, 4))):
        out[rows, j, axis] = sign
        out[rows, j, (axis + 1) % 3] = cells[:, cu]
        out[rows, j, (axis + 2) % 3] = cells[:, cv]
    return out


def _bulge_bound(V: np.ndarray, p: float, rtol: float, max_cells: int,
                 give_up: float = float("inf")) -> float:
    """A certified upper bound of ``sup_d ||(V d)^+||_p / max(V d)`` (eq. 4 over the
    vertices' own sharp support), by branch and bound over cells of the cube's faces.

    A cell is a quadrilateral of directions (scale does not matter), and on it each
    ``t_i(d) = v_i.d / v_k.d`` is linear-fractional, so its maximum is at a corner whenever
    ``v_k.d > 0`` on the corners; with ``v_k`` the vertex that is maximal at the cell's
    centre, ``t_i <= max_corners t_i`` and ``max(V d) >= v_k.d`` give the cell's bound
    ``(sum_i max(0, max_corners t_i)^p)^(1/p)``. Cells whose bound exceeds the largest
    value found by more than ``rtol`` are split.

    A vertex whose ``max_corners t_i`` is below ``thr`` (``thr^p = 1e-12 / n``) has
    ``v_i.d <= thr max(V d)`` on the whole cell, so on every cell split from it: the cell's
    children leave it out of their candidates and count it as ``thr^p`` in their sums,
    which keeps the bound an upper bound (within 1e-12) and makes a small cell's work
    follow the few vertices near its maximum rather than all of them.

    Where a value found, or a finished cell's bound, exceeds ``give_up``, it is returned
    at once: not the bound, but proof that the bound exceeds ``give_up`` too."""
    n = len(V)
    Vpad = np.concatenate((np.asarray(V, float), np.zeros((1, 3))))  # row n: no vertex
    thr = (1e-12 / n) ** (1.0 / p)

    def evaluate(cells, cand, count):
        """(the value at each cell's centre, the cell's bound, the candidates that stay
        for its children: a mask over ``cand``)."""
        X = _cell_corners(cells)  # (k, 4, 3)
        A = np.einsum("kwj,kcj->kcw", Vpad[cand], X)  # (k, 4, w); pads give 0
        Ac = A.sum(1)  # v.c at the cell's centre c (the corners' mean), up to a scale
        best = Ac.argmax(1)
        amax = np.take_along_axis(Ac, best[:, None], 1)  # (k, 1)
        value = (np.maximum(Ac, 0.0) / amax) ** p
        value = value.sum(1) ** (1.0 / p)  # (the left-out vertices only lower it)
        ak = np.take_along_axis(A, best[:, None, None].repeat(4, 1), 2)  # (k, 4, 1)
        ok = (ak[:, :, 0] > 0).all(1)
        t = np.maximum((A / np.where(ak > 0, ak, 1.0)).max(1), 0.0)  # (k, w)
        top = t.max(1, keepdims=True)
        rest = (n - count)[:, None] * (thr / top) ** p  # the left-out vertices' share
        upper = top[:, 0] * (((t / top) ** p).sum(1) + rest[:, 0]) ** (1.0 / p)
        real = np.arange(cand.shape[1])[None, :] < count[:, None]
        keep = real & ((t >= thr) | ~ok[:, None])
        return value, np.where(ok, upper, np.inf), keep

    cells = _cube_cells(2)
    cand = np.broadcast_to(np.arange(n), (len(cells), n))
    count = np.full(len(cells), n)
    best, bound = 1.0, 1.0
    while len(cells):
        chunk = max(1, 2 ** 22 // (4 * cand.shape[1]))  # about 32 MB of products at a time
        parts = [evaluate(cells[i:i + chunk], cand[i:i + chunk], count[i:i + chunk])
                 for i in range(0, len(cells), chunk)]
        value = np.concatenate([a for a, _, _ in parts])
        upper = np.concatenate([b for _, b, _ in parts])
        keep = np.concatenate([k for _, _, k in parts])
        best = max(best, float(value.max()))
        if best > give_up:
            return best
        split = upper > best * (1.0 + rtol)
        if (~split).any():
            bound = max(bound, float(upper[~split].max()))
            if bound > give_up:  # a finished cell's bound: the final one is no smaller
                return bound
        if 4 * int(split.sum()) > max_cells:  # the budget is spent: bound what is left
            bound = max(bound, float(upper[split].max()))
            break
        cells, cand, keep = cells[split], cand[split], keep[split]
        # the children's candidates: the kept ones first, the rest padded with row n
        count = keep.sum(1)
        order = np.argsort(~keep, axis=1, kind="stable")[:, :max(1, int(count.max(initial=0)))]
        cand = np.where(np.arange(order.shape[1])[None, :] < count[:, None],
                        np.take_along_axis(cand, order, 1), n)
        um, vm = 0.5 * (cells[:, 1] + cells[:, 2]), 0.5 * (cells[:, 3] + cells[:, 4])
        cells = np.concatenate([
            np.stack((cells[:, 0], a0, a1, b0, b1), 1)
            for a0, a1 in ((cells[:, 1], um), (um, cells[:, 2]))
            for b0, b1 in ((cells[:, 3], vm), (vm, cells[:, 4]))])
        cand, count = np.concatenate([cand] * 4), np.concatenate([count] * 4)
    return float(bound)


def support_ratio_bound(vertices: np.ndarray, source: np.ndarray, p: float, *,
                        rtol: float = 5e-3, max_cells: int = 100_000) -> float:
    """A certified upper bound of ``sup_d h(d) / h_source(d)`` over all directions, with
    ``h`` eq. 4 of ``vertices (n, 3)`` and ``h_source`` the sharp support of the points
    ``source (k, 3)``, both about the origin (which must be inside both hulls).

    ``h(d) = max(V d) * bulge(d)``: the containment factor ``sup max(V d) / h_source(d)``
    is exact (the largest gauge of a vertex in the source's hull), and the bulge's
    supremum is bounded by :func:`_bulge_bound`, within about ``rtol`` of it unless
    ``max_cells`` stopped the search. The bound counts every near-maximal vertex, which
    the most vertices of one facet (``k^(1/p)``) do not."""
    from scipy.spatial import ConvexHull

    V, S = np.asarray(vertices, float), np.asarray(source, float)
    eq = ConvexHull(S).equations
    containment = float((V @ eq[:, :3].T / -eq[:, 3]).max())
    return containment * _bulge_bound(V, float(p), rtol, max_cells)


def _select_vertices(hull: np.ndarray, c: np.ndarray, budget: int,
                     slack: float = 1e-12) -> np.ndarray:
    """At most ``budget`` of the hull vertices: the extremes along +-x, +-y, +-z, then
    the vertices farthest outside the hull of those kept (gauge about ``c``; in rounds of
    the farthest beyond each facet), until every hull vertex is within ``1 + slack`` of the
    kept hull in that gauge."""
    from scipy.spatial import ConvexHull, QhullError

    if len(hull) <= 6 or (len(hull) <= budget and slack <= 1e-12):
        return hull
    keep = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            k = int(np.argmax(sign * (hull[:, axis] - c[axis])))
            if k not in keep:
                keep.append(k)
    # a fourth point off the plane of the first ones, if they are coplanar
    while len(keep) < budget:
        try:
            eq = ConvexHull(hull[keep]).equations
        except (QhullError, ValueError):
            d = np.linalg.norm(hull - hull[keep].mean(0), axis=1)
            d[keep] = -1
            keep.append(int(np.argmax(d)))
            continue
        depth = -(eq[:, :3] @ c + eq[:, 3])
        if depth.min() <= 1e-12 * np.abs(hull - c).max():  # c is not inside them yet
            outside = hull @ eq[int(np.argmin(depth)), :3]
            outside[keep] = -np.inf
            keep.append(int(np.argmax(outside)))
            continue
        ratio = ((hull - c) @ eq[:, :3].T) / depth  # (points, facets)
        ratio[keep] = -np.inf
        # the farthest vertex beyond each facet, the farthest first (a batch per round)
        best = np.unique(ratio.argmax(0))
        best = best[ratio[best].max(1) > 1.0 + slack]
        if not len(best):
            break
        best = best[np.argsort(-ratio[best].max(1))]
        keep.extend(int(k) for k in best[:budget - len(keep)])
    return hull[sorted(keep)]


#: default relative support error of a body that approximates a mesh or a point set
#: (:meth:`SupportGeometry.approximate`): 0.5% of the support in every direction
MESH_TOLERANCE = 5e-3
_MAX_AUTO_P = 2000.0  # the largest exponent the automatic choice goes to


def _balanced(gauge: float, bulge: float) -> tuple[float, float, float]:
    """``(scale, lo, hi)``: the scale about the centre that centres the support ratio's
    range ``[scale / gauge, scale * bulge]`` on 1, and that range."""
    s = 2.0 / (bulge + 1.0 / gauge)
    return s, s / gauge, s * bulge


def _approximation(hull: np.ndarray, c: np.ndarray, p, tolerance, max_vertices):
    """``(kept vertices, p, scale, lo, hi)`` of the body :meth:`SupportGeometry.approximate`
    builds: vertices about ``c`` chosen until the kept hull is within half the tolerance of
    ``hull`` (or ``max_vertices`` of them), then the smallest exponent on a 1.25x ladder
    whose certified support range, balanced by the scale, is within the tolerance."""
    d = hull - c
    if max_vertices is None:
        kept = _select_vertices(d, np.zeros(3), len(d), slack=0.5 * tolerance)
    else:
        kept = _select_vertices(d, np.zeros(3), int(max_vertices))
    facets = _facets(kept)
    gauge = _gauge(facets, np.zeros(3), d)

    # the largest bulge the tolerance admits (_balanced: hi - 1 = 1 - lo <= tolerance); a
    # rung whose bulge has a lower bound above it fails, so its bound need not be finished
    admit = (1.0 + tolerance) / ((1.0 - tolerance) * gauge) * (1.0 + 1e-9)

    def attempt(pv, give_up=float("inf")):
        bulge = _bulge_bound(kept, pv, 0.1 * tolerance, 200_000, give_up)
        return (pv,) + _balanced(gauge, bulge)

    def within(out):
        return max(1.0 - out[2], out[3] - 1.0) <= tolerance

    if p is not None:
        out = attempt(float(p))
    else:
        k_max = _max_facet_vertices(kept, facets)
        # where eq. 4's bulge peaks: at the facets' normals, where their vertices tie
        probes = _probe_ratios(kept, facets[:, :3])
        pv = max(10.0, math.log(max(k_max, 2)) / (2.0 * tolerance))
        while True:  # (integral exponents: eq. 4's powers take the kernels' fast path)
            pk = float(math.ceil(min(pv, _MAX_AUTO_P)))
            last = pv >= _MAX_AUTO_P
            if last or _probed_bulge(probes, pk) <= admit:
                out = attempt(pk, float("inf") if last else admit)
                if within(out) or last:
                    break
            pv *= 1.25
    return (kept,) + out


def _probe_ratios(V: np.ndarray, D: np.ndarray, floor: float = 0.9):
    """``(probe, ratio, len(D))``: the ratios ``v.d / max(V d) >= floor`` of the vertices
    ``V`` at the unit directions ``D``, flat, with the probe each belongs to (what
    :func:`_probed_bulge` raises to a power; the ratios below ``floor`` are left out)."""
    rows, vals = [], []
    for i in range(0, len(D), 4096):
        A = D[i:i + 4096] @ V.T
        r = A / A.max(1, keepdims=True)
        k, j = np.nonzero(r >= floor)
        rows.append(k + i)
        vals.append(r[k, j])
    return np.concatenate(rows), np.concatenate(vals), len(D)


def _probed_bulge(probes, p: float) -> float:
    """The largest ``eq4(V, d) / max(V d)`` over the probe directions of ``probes``
    (:func:`_probe_ratios`), without the terms it left out: a lower bound of the bulge's
    supremum."""
    rows, vals, count = probes
    return float(np.bincount(rows, vals ** p, minlength=count).max()) ** (1.0 / p)


def load_mesh(mesh, name: str = "mesh"):
    """``mesh`` as a ``trimesh.Trimesh``: the mesh itself, or a file that ``trimesh.load``
    reads (STL, OBJ, PLY, ...). A ``TypeError`` names a wrong type and a ``ValueError`` a
    file that cannot be read or holds fewer than 4 vertices."""
    import os

    if isinstance(mesh, (str, bytes, os.PathLike)):
        import trimesh

        path = mesh
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as err:  # noqa: BLE001 - trimesh raises many types
            raise ValueError(f"{name}: trimesh could not read {path!r} ({err})") from None
    if not hasattr(mesh, "vertices"):
        raise TypeError(f"{name} must be a trimesh.Trimesh or a file path, got "
                        f"{type(mesh).__name__}")
    pts = np.asarray(mesh.vertices)
    if pts.ndim != 2 or pts.shape[0] < 4:
        raise ValueError(f"{name} has {pts.shape[0] if pts.ndim == 2 else 0} vertices; a "
                         "body needs at least 4 (an empty or unreadable file?)")
    return mesh


def fibonacci_sphere(n: int, *, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``n`` nearly uniform unit directions (n x 3)."""
    i = torch.arange(n, dtype=dtype) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return torch.stack((torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi),
                        torch.cos(phi)), dim=-1)


class SupportGeometry(nn.Module):
    r"""A smooth convex body with support function (eq. 4)

    .. math:: h(x) = c^T x + \Big(\sum_i \max((v_i - c)^T x, 0)^p\Big)^{1/p}

    about a growth centre ``c`` that lies strictly inside the hull of the vertices ``v_i``.
    The body is the hull of the vertices, smoothed (and slightly inflated) by ``p``; it tends
    to the sharp polytope as ``p`` grows. Growth distances (``torchgpe.growth_distance``)
    scale bodies about their centres.

    Args:
        vertices: (n x 3) vertices in the body frame, float32 or float64.
        p: the exponent, ``p > 2``. Stable for ``p`` up to several hundred.
        learnable: if True, ``vertices`` and ``p`` are ``nn.Parameter``\ s, else buffers.
        center: growth centre in the body frame: the string ``"centroid"`` (the default)
            for the mean of the vertices (always inside a 3-D hull), ``None`` for the
            body-frame origin, or a (3,) tensor. Raises ``ValueError`` if it is not
            strictly inside the hull.

    Attributes:
        vertices: (n x 3) tensor.
        p: () tensor, the exponent itself.
        center: (3,) buffer.
    """

    def __init__(self, vertices, p=10.0, *, learnable: bool = False, center="centroid"):
        super().__init__()
        vertices = _as_float_tensor("vertices", vertices)
        check_float_tensor("vertices", vertices, last_dims=(3,))
        if vertices.ndim != 2:
            raise ValueError(f"vertices must have shape (n, 3), got {tuple(vertices.shape)}")
        vertices = _distinct_rows(vertices)
        if vertices.shape[0] < 4:
            raise ValueError(f"vertices must hold at least 4 points, got {vertices.shape[0]}")
        p_t = _as_float_tensor("p", p, dtype=vertices.dtype)
        if p_t.numel() != 1:
            raise ValueError(f"p must be a scalar, got shape {tuple(p_t.shape)}")
        p_t = p_t.reshape(()).to(vertices.dtype)
        if not bool(torch.isfinite(p_t)) or float(p_t) <= 2.0:
            raise ValueError(f"p must be a finite number > 2 (eq. 4 needs p > 2), got {float(p_t)}")
        verts_np = vertices.detach().cpu().double().numpy()
        if isinstance(center, str):
            if center != "centroid":
                raise ValueError(f"center must be None, 'centroid' or a (3,) tensor, got {center!r}")
            c = vertices.detach().mean(0)
        elif center is None:
            c = torch.zeros(3, dtype=vertices.dtype, device=vertices.device)
        else:
            c = _as_float_tensor("center", center, dtype=vertices.dtype)
            check_float_tensor("center", c, last_dims=(3,))
            if c.ndim != 1:
                raise ValueError(f"center must have shape (3,), got {tuple(c.shape)}")
            c = c.detach().to(vertices.dtype)
        scale = float(np.abs(verts_np - c.cpu().double().numpy()).max())
        margin = _interior_margin(verts_np, c.cpu().double().numpy())
        if not margin > 1e-9 * scale:
            width = _hull_width(verts_np)
            if width <= 1e-8 * scale:
                raise ValueError(
                    f"vertices span a flat hull: {width:.3g} thick across {scale:.3g}, so no "
                    "growth centre lies inside it. A body needs volume: give the sheet a "
                    "thickness (e.g. extrude the mesh).")
            advice = ("Pass a (3,) interior point, or re-centre the vertices" if isinstance(
                center, str) else "Pass center='centroid', a (3,) interior point, or "
                "re-centre the vertices")
            raise ValueError(
                "the growth centre (center=None means the body-frame origin, 'centroid' the "
                "vertices' mean) must lie strictly inside the convex hull of vertices; its "
                f"distance inside is {margin:.3g}. {advice}.")
        vertices = vertices.detach().clone()
        if learnable:
            self.vertices = nn.Parameter(vertices)
            self.p = nn.Parameter(p_t.detach().clone())
        else:
            self.register_buffer("vertices", vertices)
            self.register_buffer("p", p_t.detach().clone())
        self.register_buffer("center", c.clone())
        self._bounds_source = None  # (lo, source hull about the centre): see support_bounds
        self._fit = None  # how a constructor's fit depends on p: see at_p

    @property
    def support_bounds(self) -> tuple[float, float] | None:
        """``(lo, hi)``: ``lo <= h_model(d) / h_source(d) <= hi`` in every direction ``d``,
        about the growth centre, where a constructor approximated a source shape
        (:meth:`fit_polytope`, :meth:`from_mesh`); else None.

        ``lo`` is exact for the construction (the kept vertices' hull, scaled as
        fitted). ``hi`` is a certified bound of the supremum, within about 0.5% of it
        (:func:`support_ratio_bound`, a branch and bound over directions; computed on
        first use and remembered, from the vertices at that time: milliseconds for tens
        of vertices, seconds for thousands)."""
        if self._bounds_source is None:
            return None
        lo, source, hi = self._bounds_source
        if hi is None:
            V = self.centered_vertices.detach().cpu().double().numpy()
            hi = support_ratio_bound(V, source, float(self.p.detach()))
            self._bounds_source = (lo, source, hi)
        return lo, hi

    def _set_source(self, lo: float, source: np.ndarray, hi: float | None = None) -> None:
        """Record the source shape (points about the growth centre), ``lo`` and, where the
        constructor certified it already, ``hi``."""
        self._bounds_source = (float(lo), np.asarray(source, dtype=float),
                               None if hi is None else float(hi))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(cls, half_extents, p=10.0, **kwargs) -> "SupportGeometry":
        """Box with (3,) ``half_extents``, centred at the origin (8 vertices)."""
        he = _as_float_tensor("half_extents", half_extents)
        if he.shape != (3,) or not bool((he > 0).all() & torch.isfinite(he).all()):
            raise ValueError(f"half_extents must be 3 finite positive numbers, got {he.tolist()}")
        signs = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                             dtype=he.dtype)
        kwargs.setdefault("center", None)  # the centroid, exactly
        return cls(signs * he, p, **kwargs)

    @classmethod
    def prism(cls, sides: int, radius: float, half_height: float, p=10.0, *,
              dtype: torch.dtype = torch.float64, **kwargs) -> "SupportGeometry":
        """Right prism over a regular ``sides``-gon of circumradius ``radius`` along z.

        It has ``2 * sides`` vertices, the first at angle 0 in the x-y plane.
        """
        check_int("sides", sides, 3)
        if not (radius > 0 and half_height > 0):
            raise ValueError(f"radius and half_height must be positive, got {radius}, {half_height}")
        ang = torch.arange(int(sides), dtype=dtype) * (2 * math.pi / sides)
        ring = torch.stack((radius * torch.cos(ang), radius * torch.sin(ang)), dim=-1)
        top = torch.cat((ring, torch.full((int(sides), 1), half_height, dtype=dtype)), -1)
        bottom = torch.cat((ring, torch.full((int(sides), 1), -half_height, dtype=dtype)), -1)
        kwargs.setdefault("center", None)  # the centroid, without the ring's rounding
        return cls(torch.cat((top, bottom)), p, **kwargs)

    @classmethod
    def from_points(cls, points, p=10.0, **kwargs) -> "SupportGeometry":
        """Body from a point cloud (k x 3), keeping only its convex-hull vertices."""
        from scipy.spatial import ConvexHull, QhullError

        pts = _as_float_tensor("points", points)
        check_float_tensor("points", pts, last_dims=(3,))
        if pts.ndim != 2:
            raise ValueError(f"points must have shape (k, 3), got {tuple(pts.shape)}")
        try:
            idx = ConvexHull(pts.detach().cpu().double().numpy()).vertices
        except (QhullError, ValueError):
            raise ValueError("points must span a 3-D convex hull") from None
        return cls(pts[torch.as_tensor(np.sort(idx))], p, **kwargs)

    @classmethod
    def fit_polytope(cls, points, p=10.0, **kwargs) -> "SupportGeometry":
        r"""Body that best matches a sharp polytope's support function at this ``p``.

        Eq. 4 over a polytope's vertices overshoots the polytope's support by a factor
        of about 1 in vertex directions and ``k^(1/p)`` along the normal of a facet with
        ``k`` vertices; every other near-maximal vertex adds to it too. Scaling the
        vertices about the growth centre by ``k_max^(-1/(2p))`` splits the facets' error
        between inside and outside (faces slightly outside, corners slightly rounded
        inside). For a polytope with few vertices per direction (boxes, prisms) the
        result is then within about ``k_max^(1/(2p)) - 1`` of the polytope; for a finely
        tessellated round one it is not. ``support_bounds`` holds the certified bounds.
        This is the nominal model the estimation experiments use.

        Args:
            points: (k x 3) points whose hull is the polytope; only hull vertices are kept.
            p: the exponent.
            **kwargs: as for the constructor (``center`` defaults to ``"centroid"``).
        """

        kwargs.setdefault("center", "centroid")
        body = cls.from_points(points, p, **kwargs)
        v = body.vertices.detach().cpu().double().numpy()
        k_max = _max_facet_vertices(v)
        scale = k_max ** (-1.0 / (2.0 * float(body.p.detach())))
        c = body.center
        fitted = (body.vertices.detach() - c) * scale + c
        kwargs["center"] = c
        out = cls(fitted, p, **kwargs)
        out._set_source(scale, v - c.detach().cpu().double().numpy())
        out._fit = ("polytope", float(k_max))
        return out

    @classmethod
    def approximate(cls, points, p: float | None = None, *,
                    tolerance: float = MESH_TOLERANCE, max_vertices: int | None = None,
                    center="centroid", learnable: bool = False,
                    dtype: torch.dtype = torch.float64) -> "SupportGeometry":
        """The body whose support is within ``tolerance`` of the convex hull of ``points``
        in every direction: ``1 - tolerance <= h_model(d) / h_hull(d) <= 1 + tolerance``
        about the growth centre, certified (``support_bounds`` holds the bounds achieved).

        Hull vertices are kept greedily (each the one farthest outside the hull of those
        kept, from the extremes along the axes) until the kept hull is within half the
        tolerance of the whole; ``p``, when not given, is the smallest on a 1.25x ladder
        (up to 2000) whose certified bulge fits the tolerance; the vertices are then scaled
        about the centre so that the error is split between inside and outside. A box
        takes its 8 corners at ``p = 139``, a 32-sided cylinder (trimesh's) its 64 at 434.

        Args:
            points: (k x 3) points (or a mesh's vertices); only hull vertices are used.
            p: the exponent, or None to choose it from the tolerance.
            tolerance: the relative support error allowed, in (0, 0.5).
            max_vertices: at most this many vertices (at least 6), or None to follow the
                tolerance.
            center, learnable, dtype: as for the constructor; ``center`` defaults to
                ``"centroid"``, the mean of the hull's vertices.

        A ``UserWarning`` gives the achieved bound where a ``p`` or ``max_vertices`` the
        caller fixed (or the largest automatic ``p``) does not reach the tolerance.
        """
        if not (isinstance(tolerance, (int, float)) and 0 < tolerance < 0.5):
            raise ValueError(f"tolerance must be a number in (0, 0.5), got {tolerance!r}")
        if max_vertices is not None:  # the six extremes along the axes come first
            check_int("max_vertices", max_vertices, 6)
        if p is not None:
            _as_float_tensor("p", p)  # (its range is checked by the constructor)
        body = cls.from_points(_as_float_tensor("points", points, dtype=dtype).to(dtype), 10.0,
                               center=center)
        hull = body.vertices.detach().cpu().double().numpy()
        c = body.center.detach().cpu().double().numpy()
        kept, pv, scale, lo, hi = _approximation(hull, c, p, float(tolerance), max_vertices)
        err = max(1.0 - lo, hi - 1.0)
        if err > tolerance * (1 + 1e-9):
            import warnings

            fixed = [f"{k}={v!r}" for k, v in (("p", p), ("max_vertices", max_vertices))
                     if v is not None] or [f"p={pv:g} (the largest automatic p)"]
            warnings.warn(f"the body's support is within [{lo:.4f}, {hi:.4f}] of the hull's, "
                          f"outside the tolerance {tolerance:g}, with {', '.join(fixed)}",
                          UserWarning, stacklevel=3)
        verts = torch.as_tensor(kept * scale + c, dtype=dtype)
        out = cls(verts, pv, center=body.center, learnable=learnable)
        out._set_source(lo, hull - c, hi)
        out._fit = ("approximate", float(scale), float(_gauge(_facets(kept), np.zeros(3),
                                                              hull - c)))
        return out

    @classmethod
    def from_mesh(cls, mesh, p: float | None = None, *, tolerance: float = MESH_TOLERANCE,
                  max_vertices: int | None = None, center="centroid",
                  learnable: bool = False, dtype: torch.dtype = torch.float64
                  ) -> "SupportGeometry":
        """Body from the convex hull of a mesh, a ``trimesh.Trimesh`` or a file path that
        ``trimesh.load`` reads (STL, OBJ, PLY, ...), within ``tolerance`` of the hull's
        support (:meth:`approximate`, whose arguments it takes)."""
        pts = np.asarray(load_mesh(mesh).vertices, dtype=float)
        return cls.approximate(torch.as_tensor(pts, dtype=dtype), p, tolerance=tolerance,
                               max_vertices=max_vertices, center=center,
                               learnable=learnable, dtype=dtype)

    def at_p(self, p) -> "SupportGeometry":
        """This body at the exponent ``p``: the same vertices, refitted about the same
        centre where the constructor's fit depends on ``p`` (:meth:`fit_polytope` scales
        them by ``k_max^(-1/(2p))``; :meth:`approximate` balances the support error at
        the new ``p``), so that a larger ``p`` gives a sharper body of the same source.

        The new body's vertices and ``p`` are functions of this one's (differentiable,
        for learnable bodies; buffers, not parameters, of the new body), and
        ``support_bounds`` holds the new fit's bounds. This is how the estimators
        sharpen a model (:meth:`ContactModel.sharpened`)."""
        p_t = _as_float_tensor("p", p)
        if p_t.numel() != 1 or not bool(torch.isfinite(p_t).all()) or not float(p_t) > 2.0:
            raise ValueError(f"p must be a finite number > 2, got {p!r}")
        p_new, p_old = float(p_t), float(self.p.detach())
        ratio, bounds = 1.0, None
        if self._fit is not None and self._fit[0] == "polytope":
            k_max = self._fit[1]
            ratio = k_max ** (-1.0 / (2.0 * p_new)) / k_max ** (-1.0 / (2.0 * p_old))
            lo, source, _ = self._bounds_source
            bounds = (lo * ratio, source, None)
        elif self._fit is not None:  # approximate: the kept vertices, balanced at p_new
            scale, gauge = self._fit[1], self._fit[2]
            kept = (self.centered_vertices.detach().cpu().double().numpy()) / scale
            bulge = _bulge_bound(kept, p_new, 5e-4, 200_000)
            new_scale, lo, hi = _balanced(gauge, bulge)
            ratio = new_scale / scale
            bounds = (lo, self._bounds_source[1], hi)
        out = SupportGeometry.__new__(SupportGeometry)
        nn.Module.__init__(out)
        out.register_buffer("vertices", self.center + self.centered_vertices * ratio)
        out.register_buffer("p", self.p + (p_new - p_old))  # exactly p_new
        out.register_buffer("center", self.center.detach().clone())
        out._bounds_source = bounds
        out._fit = None if self._fit is None else (
            self._fit if self._fit[0] == "polytope" else ("approximate", self._fit[1] * ratio,
                                                          self._fit[2]))
        return out

    # ------------------------------------------------------------------ evaluation
    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def centered_vertices(self) -> torch.Tensor:
        """(n x 3) vertices relative to the growth centre (differentiable)."""
        return self.vertices - self.center

    def check_p(self) -> None:
        """Raise ``ValueError`` if a learnable ``p`` has left the valid range ``p > 2``."""
        pt = self.p.detach()
        if all_true((pt > 2.0) & torch.isfinite(pt)):  # (skipped under vmap)
            return
        p = float(pt)
        if not p > 2.0 or not math.isfinite(p):
            raise ValueError(f"p must stay > 2, but the geometry's p is {p}; "
                             "lower the learning rate or constrain p")

    def _evaluate(self, x: torch.Tensor, pose: torch.Tensor | None, hessian: bool):
        check_float_tensor("x", x, last_dims=(3,))
        check_same_dtype_device("vertices", self.vertices, x=x)
        self.check_p()
        if pose is not None:
            check_float_tensor("pose", pose, last_dims=(7,))
            check_same_dtype_device("vertices", self.vertices, pose=pose)
            shape = broadcast_batch(x=x.shape[:-1], pose=pose.shape[:-1])
            R = quaternion_to_matrix(pose[..., 3:]).expand(shape + (3, 3))
            x_local = (x.unsqueeze(-2).expand(shape + (1, 3)) @ R).squeeze(-2)
        else:
            shape, R, x_local = x.shape[:-1], None, x
        if not all_true(x_local.detach().norm(dim=-1) > 0):
            raise ValueError("x must be nonzero directions")
        flat = x_local.reshape(-1, 3)
        T = support_terms(self.centered_vertices, self.p.reshape(1), flat, hessian=hessian)
        h, s = T.h.reshape(shape), T.s.reshape(shape + (3,))
        H = T.H.reshape(shape + (3, 3)) if hessian else None
        return shape, R, h, s, H

    def support(self, x: torch.Tensor, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Support function ``h`` (eq. 4), or ``h_bar(q, x)`` (eq. 6) with a pose.

        Args:
            x: (... x 3) directions (any nonzero length; ``h`` is 1-homogeneous).
            pose: optional (... x 7) body poses, broadcast against ``x``.

        Returns:
            (...) support values.
        """
        shape, R, h, _, _ = self._evaluate(x, pose, False)
        c = self.center if pose is None else pose[..., :3] + (R @ self.center.unsqueeze(-1))[..., 0]
        return h + (x * c).sum(-1)

    def support_point(self, x: torch.Tensor, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Support point ``s = dh/dx`` (eq. 5), or ``s_bar(q, x)`` (eq. 6): (... x 3)."""
        shape, R, _, s, _ = self._evaluate(x, pose, False)
        if pose is None:
            return s + self.center
        return pose[..., :3] + (R @ (s + self.center).unsqueeze(-1)).squeeze(-1)

    def support_point_jacobian(self, x: torch.Tensor,
                               pose: torch.Tensor | None = None) -> torch.Tensor:
        """``ds/dx`` (... x 3 x 3): symmetric, positive semidefinite, with ``(ds/dx) x = 0``."""
        shape, R, _, _, H = self._evaluate(x, pose, True)
        if pose is None:
            return H
        return R @ H @ R.transpose(-1, -2)

    def surface_points(self, n: int = 2000, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Support points over ``n`` directions: a sampling of the surface (n x 3)."""
        d = fibonacci_sphere(n, dtype=self.vertices.dtype).to(self.vertices.device)
        return self.support_point(d, pose)

    def extra_repr(self) -> str:
        return (f"num_vertices={self.num_vertices}, p={float(self.p.detach()):.4g}, "
                f"learnable={any(q.requires_grad for q in self.parameters())}")


#: what a one-piece SupportCompound reads from its piece
_PIECE_ATTRIBUTES = frozenset(("num_vertices", "p", "vertices", "center", "centered_vertices",
                               "support_bounds"))


class SupportCompound(nn.Module):
    """A union of convex ``SupportGeometry`` pieces in one body frame (paper Sec. IV-A).

    Pieces may have different vertex counts; ``growth_distance`` between two compounds
    computes the features of every pair of pieces in one batched call.

    Args:
        pieces: sequence of ``SupportGeometry`` sharing dtype and device. Each piece has
            its own growth centre (typically ``center="centroid"``).
    """

    def __init__(self, pieces: Sequence[SupportGeometry]):
        super().__init__()
        pieces = list(pieces)
        if not pieces:
            raise ValueError("pieces must hold at least one SupportGeometry")
        for k, piece in enumerate(pieces):
            if not isinstance(piece, SupportGeometry):
                raise ValueError(f"pieces[{k}] must be a SupportGeometry, got {type(piece).__name__}")
            check_same_dtype_device("pieces[0].vertices", pieces[0].vertices,
                                    **{f"pieces[{k}].vertices": piece.vertices})
        self.pieces = nn.ModuleList(pieces)

    @classmethod
    def from_point_sets(cls, point_sets, p=10.0, *, center="centroid",
                        learnable: bool = False) -> "SupportCompound":
        """One piece per (k_i x 3) point set, each the smoothed hull of its points."""
        return cls([SupportGeometry.from_points(pts, p, center=center, learnable=learnable)
                    for pts in point_sets])

    @classmethod
    def from_meshes(cls, meshes, p: float | None = None, *,
                    tolerance: float = MESH_TOLERANCE, center="centroid",
                    learnable: bool = False,
                    dtype: torch.dtype = torch.float64) -> "SupportCompound":
        """One piece per convex ``trimesh.Trimesh`` (e.g. a convex decomposition), each
        within ``tolerance`` of its hull (:meth:`SupportGeometry.from_mesh`)."""
        return cls([SupportGeometry.from_mesh(m, p, tolerance=tolerance, center=center,
                                              learnable=learnable, dtype=dtype)
                    for m in meshes])

    @classmethod
    def from_mesh_decomposition(cls, mesh, p: float | None = None, *,
                                tolerance: float = MESH_TOLERANCE, learnable: bool = False,
                                dtype: torch.dtype = torch.float64,
                                **decomposition) -> "SupportCompound":
        """Pieces of a CoACD convex decomposition of ``mesh``, cached on disk, each within
        ``tolerance`` of its piece's hull (:meth:`SupportGeometry.approximate`).

        Args:
            mesh: a ``trimesh.Trimesh`` or ``(vertices, faces)``.
            p: exponent of every piece, or None to choose each from the tolerance.
            tolerance: the relative support error allowed per piece.
            **decomposition: arguments of :func:`torchgpe.geometry.convex_decomposition`
                (``threshold``, ``max_convex_hull``, ``seed``, ``cache_dir``, ...).
        """
        from .decomposition import convex_decomposition

        pieces = convex_decomposition(mesh, **decomposition)
        return cls([SupportGeometry.approximate(torch.as_tensor(v, dtype=dtype), p,
                                                tolerance=tolerance, learnable=learnable,
                                                dtype=dtype) for v in pieces])

    def __len__(self) -> int:
        return len(self.pieces)

    def __getattr__(self, name: str):
        """A one-piece compound reads as its piece: ``num_vertices``, ``p``, ``vertices``,
        ``center``, ``centered_vertices`` and ``support_bounds`` are the piece's (read
        them from ``pieces[k]`` where there are several)."""
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name not in _PIECE_ATTRIBUTES:
                raise
        pieces = self._modules.get("pieces") if "_modules" in self.__dict__ else None
        if pieces is not None and len(pieces) == 1:
            return getattr(pieces[0], name)
        raise AttributeError(f"this SupportCompound has {0 if pieces is None else len(pieces)} "
                             f"pieces, each with its own {name}: read pieces[k].{name}")

    @property
    def num_pieces(self) -> int:
        return len(self.pieces)

    @property
    def dtype(self) -> torch.dtype:
        return self.pieces[0].vertices.dtype

    def stacked(self):
        """Pieces as padded tensors.

        Returns:
            vertices (m x n_max x 3), centred on each piece's centre and padded with zero
            vertices (a zero vertex adds ``max(0, 0)^p = 0`` to eq. 4, so padding is exact);
            p (m,); centers (m x 3).
        """
        n_max = max(pc.num_vertices for pc in self.pieces)
        verts = []
        for pc in self.pieces:
            v = pc.centered_vertices
            if v.shape[0] < n_max:
                v = torch.cat((v, v.new_zeros(n_max - v.shape[0], 3)))
            verts.append(v)
        return (torch.stack(verts), torch.stack([pc.p for pc in self.pieces]),
                torch.stack([pc.center for pc in self.pieces]))

    def check_p(self) -> None:
        for pc in self.pieces:
            pc.check_p()
