"""CoACD convex decomposition, cached, into a SupportCompound (the automatic route)."""

from __future__ import annotations

import numpy as np
import pytest

import torchgpe as tg
from torchgpe.geometry import convex_decomposition

pytest.importorskip("coacd")
trimesh = pytest.importorskip("trimesh")


def _inside(pieces, pts):
    from scipy.spatial import Delaunay
    return np.stack([Delaunay(v).find_simplex(pts) >= 0 for v in pieces]).any(0)


@pytest.mark.parametrize("shape", ["rect", "hex"])
def test_hole_block_decomposes_into_convex_pieces(shape, tmp_path):
    from torchgpe.datasets import peg_in_hole as pih

    spec = pih.rect_peg() if shape == "rect" else pih.hex_peg()
    mesh = pih.hole_mesh(spec)
    assert mesh.is_watertight
    hand = sum(trimesh.convex.convex_hull(v).volume for v in spec.hole_pieces)
    assert mesh.volume == pytest.approx(hand, rel=1e-9)  # the union of the hand-built pieces
    pieces = convex_decomposition(mesh, threshold=0.05, cache_dir=tmp_path)
    assert 2 <= len(pieces) <= 12
    vol = sum(trimesh.convex.convex_hull(v).volume for v in pieces)
    assert vol == pytest.approx(mesh.volume, rel=0.05)
    # the opening stays open, the walls are covered
    hole_axis = np.array([[0.0, 0.0, -0.02], [0.0, 0.0, -0.001], [0.005, 0.005, -0.03]])
    assert not _inside(pieces, hole_axis).any()
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds
    probe = lo + (hi - lo) * rng.random((2000, 3))
    probe = probe[_inside(spec.hole_pieces, probe)]  # inside the block's material
    assert len(probe) > 500 and _inside(pieces, probe).mean() > 0.95
    comp = tg.SupportCompound.from_mesh_decomposition(mesh, threshold=0.05,
                                                      cache_dir=tmp_path)
    assert len(comp) == len(pieces)


def test_decomposition_is_cached(tmp_path, monkeypatch):
    import coacd

    box = trimesh.creation.box((0.1, 0.2, 0.05))
    first = convex_decomposition(box, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 1

    def boom(*a, **k):
        raise AssertionError("CoACD ran again despite the cache")

    monkeypatch.setattr(coacd, "run_coacd", boom)
    again = convex_decomposition(box, cache_dir=tmp_path)
    assert len(again) == len(first) and all(np.array_equal(a, b) for a, b in zip(first, again))
    with pytest.raises(AssertionError, match="CoACD ran"):  # other settings: another key
        convex_decomposition(box, threshold=0.1, cache_dir=tmp_path)


def test_decomposition_bad_input():
    with pytest.raises(TypeError, match="mesh"):
        convex_decomposition(3.0)
    with pytest.raises(ValueError, match="faces"):
        convex_decomposition((np.zeros((4, 3)), np.zeros((2, 4), dtype=int)))
    with pytest.raises(ValueError, match="threshold"):
        convex_decomposition(trimesh.creation.box((1, 1, 1)), threshold=0.0, cache_dir=False)
