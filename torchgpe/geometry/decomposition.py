"""Convex decomposition of meshes with CoACD, cached on disk.

A non-convex object or environment enters the estimator as a compound of convex pieces
(paper Sec. IV-A). Hand-built pieces are best where they are easy; for an arbitrary mesh,
:func:`convex_decomposition` runs CoACD once and caches its pieces, keyed by the mesh and
the settings, and :meth:`SupportCompound.from_mesh_decomposition` turns them into smooth
bodies.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np

from .._optional import require

__all__ = ["convex_decomposition", "default_cache_dir"]


def default_cache_dir() -> str:
    """``$TORCHGPE_CACHE/coacd``, or ``~/.cache/torchgpe/coacd``."""
    root = os.environ.get("TORCHGPE_CACHE",
                          os.path.join(os.path.expanduser("~"), ".cache", "torchgpe"))
    return os.path.join(root, "coacd")


def _key(vertices: np.ndarray, faces: np.ndarray, settings: dict) -> str:
    coacd = require("coacd", "convex decomposition")

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(repr(sorted(settings.items())).encode())
    h.update(str(getattr(coacd, "__version__", "")).encode())
    return h.hexdigest()[:32]


def _check_faces(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """``faces`` as int32 indices, or a ``ValueError`` for what CoACD would crash on (an
    index out of range or negative, non-integral indices, too few faces)."""
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        if not (np.issubdtype(faces.dtype, np.floating) and np.isfinite(faces).all()
                and (faces == np.round(faces)).all()):
            raise ValueError(f"mesh faces must be integer vertex indices, got {faces.dtype}")
    if num_vertices < 4 or len(faces) < 4:
        raise ValueError(f"mesh must have at least 4 vertices and 4 faces, got "
                         f"{num_vertices} and {len(faces)}")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= num_vertices:
        raise ValueError(f"mesh faces index vertices {int(faces.min())}..{int(faces.max())}, "
                         f"outside 0..{num_vertices - 1}")
    return faces.astype(np.int32)


def convex_decomposition(mesh, *, threshold: float = 0.05, max_convex_hull: int = -1,
                         seed: int = 0, cache_dir: str | bool | None = None,
                         **coacd_settings) -> list[np.ndarray]:
    """Convex pieces of a mesh by CoACD: a list of (k_i x 3) vertex arrays.

    Args:
        mesh: a ``trimesh.Trimesh`` or a ``(vertices, faces)`` pair, watertight (a mesh
            that is not raises a ``ValueError``, since CoACD's preprocessing would not
            terminate; with ``preprocess_mode='off'`` it gives a ``UserWarning``).
        threshold: CoACD's concavity threshold (smaller: more, finer pieces).
        max_convex_hull: cap on the number of pieces (-1: none).
        seed: CoACD's random seed (its search is randomised).
        cache_dir: where pieces are cached (``None``: :func:`default_cache_dir`;
            ``False``: no cache). The key is a hash of the mesh and every setting.
        **coacd_settings: further arguments of ``coacd.run_coacd``.
    """
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        try:
            vertices, faces = (np.asarray(a) for a in mesh)
        except (TypeError, ValueError):
            raise TypeError("mesh must be a trimesh.Trimesh or a (vertices, faces) pair") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"mesh must have (n, 3) vertices and (f, 3) faces, got "
                         f"{vertices.shape} and {faces.shape}")
    if not np.isfinite(vertices).all():
        raise ValueError("mesh vertices must be finite")
    faces = _check_faces(faces, len(vertices))
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    import trimesh

    if not trimesh.Trimesh(vertices, faces, process=False).is_watertight:
        if coacd_settings.get("preprocess_mode", "auto") != "off":
            raise ValueError(
                "mesh is not watertight (open edges or non-manifold): CoACD's preprocessing "
                "does not terminate on such meshes. Close it first (e.g. "
                "trimesh.repair.fill_holes), or pass preprocess_mode='off' to decompose "
                "the surface as it is.")
        import warnings

        warnings.warn("mesh is not watertight (open edges or non-manifold): CoACD "
                      "decomposes its surface as it is (preprocess_mode='off'), and a hole it "
                      "does not close is filled in or lost. Check the pieces, or close the "
                      "mesh first (trimesh.repair.fill_holes).", UserWarning, stacklevel=2)
    settings = dict(threshold=float(threshold), max_convex_hull=int(max_convex_hull),
                    seed=int(seed), **coacd_settings)
    path = None
    if cache_dir is not False:
        directory = default_cache_dir() if cache_dir is None else str(cache_dir)
        path = os.path.join(directory, _key(vertices, faces, settings) + ".npz")
        if os.path.exists(path):
            with np.load(path) as data:
                return [data[f"piece{k}"] for k in range(int(data["count"]))]
    coacd = require("coacd", "convex decomposition")

    coacd.set_log_level("error")  # CoACD logs every step to C stdout otherwise
    parts = coacd.run_coacd(coacd.Mesh(vertices.astype(np.float64), faces.astype(np.int32)),
                            **settings)
    pieces = [np.asarray(v, dtype=np.float64) for v, _ in parts]
    if path is not None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = path + ".tmp.npz"
        np.savez(tmp, count=len(pieces), **{f"piece{k}": v for k, v in enumerate(pieces)})
        os.replace(tmp, path)
    return pieces
