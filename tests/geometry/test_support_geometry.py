"""SupportGeometry: eq. 4-6 against independent NumPy formulas, autograd and properties."""

import math

import numpy as np
import pytest
import torch
import trimesh
from torch.autograd import gradcheck

import torchgpe as tg
from torchgpe.geometry._support import support_terms
from _helpers import BATCH_SHAPES, DTYPES, make_generator, random_body, random_pose


def numpy_support(V, c, p, x):
    """Reference eq. 4 in log-space NumPy (independent of the torch kernel)."""
    a = np.maximum((V - c) @ x, 0.0)
    M = a.max()
    return float(M * np.sum((a / M) ** p) ** (1.0 / p) + c @ x)


@pytest.mark.parametrize("p", [2.05, 3.0, 10.0, 40.0, 200.0, 500.0])
@pytest.mark.parametrize("dtype", DTYPES)
def test_support_matches_numpy_and_is_finite(p, dtype):
    gen = make_generator(1)
    body = random_body(gen, n=12, p=p, elongation=(30.0, 5.0, 1.0), dtype=dtype)
    x = torch.randn(200, 3, generator=gen, dtype=torch.float64).to(dtype)
    h = body.support(x)
    s = body.support_point(x)
    H = body.support_point_jacobian(x)
    for t in (h, s, H):
        assert torch.isfinite(t).all()
    V, c = body.vertices.double().numpy(), body.center.double().numpy()
    ref = np.array([numpy_support(V, c, p, xi) for xi in x.double().numpy()])
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(h.double().numpy(), ref, rtol=tol, atol=tol * 30)


def test_large_coordinates_do_not_overflow():
    body = tg.SupportGeometry.box(torch.tensor([1e3, 2e3, 5e2], dtype=torch.float32), p=200.0)
    x = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    h = body.support(x)
    assert torch.isfinite(h).all()
    np.testing.assert_allclose(h[1].item(), 5e2 * 4 ** (1 / 200), rtol=1e-5)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_support_point_is_gradient_and_jacobian_is_hessian(shape):
    gen = make_generator(2)
    body = random_body(gen, n=9, p=6.0)
    x = torch.randn(shape + (3,), generator=gen, dtype=torch.float64, requires_grad=True)
    h = body.support(x)
    assert h.shape == shape
    (g,) = torch.autograd.grad(h.sum(), x)
    s = body.support_point(x)
    assert s.shape == shape + (3,)
    torch.testing.assert_close(s, g)
    H = body.support_point_jacobian(x.detach())
    assert H.shape == shape + (3, 3)
    xf = x.detach().reshape(-1, 3)
    for k in range(xf.shape[0]):
        Jk = torch.autograd.functional.jacobian(body.support_point, xf[k])
        torch.testing.assert_close(H.reshape(-1, 3, 3)[k], Jk)


def test_hessian_properties_and_homogeneity():
    gen = make_generator(3)
    body = random_body(gen, n=15, p=12.0)
    x = torch.randn(100, 3, generator=gen, dtype=torch.float64)
    H = body.support_point_jacobian(x)
    torch.testing.assert_close(H, H.transpose(-1, -2))
    torch.testing.assert_close((H @ x.unsqueeze(-1)).squeeze(-1), torch.zeros_like(x),
                               atol=1e-12, rtol=0)
    assert (torch.linalg.eigvalsh(H) > -1e-10).all()
    torch.testing.assert_close(body.support(3.7 * x), 3.7 * body.support(x))
    torch.testing.assert_close(body.support_point(3.7 * x), body.support_point(x))
    # sublinearity (Theorem 2): h(x + y) <= h(x) + h(y)
    y = torch.randn(100, 3, generator=gen, dtype=torch.float64)
    assert (body.support(x + y) <= body.support(x) + body.support(y) + 1e-12).all()


def test_growing_p_approaches_the_polytope():
    gen = make_generator(4)
    pts = torch.randn(10, 3, generator=gen, dtype=torch.float64)
    x = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    sharp = None
    gaps = []
    for p in (4.0, 16.0, 64.0, 256.0):
        body = tg.SupportGeometry.from_points(pts, p, center="centroid")
        if sharp is None:
            sharp = ((body.vertices @ x.T).max(0).values)
        h = body.support(x)
        n = body.num_vertices
        # (max_i v_i.x) <= h <= n^(1/p) (max_i v_i.x) about the centre
        c = body.center @ x.T
        assert (h - c >= sharp - c - 1e-12).all()
        assert (h - c <= n ** (1 / p) * (sharp - c) + 1e-12).all()
        gaps.append(float((h - sharp).abs().max()))
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 1e-2 * gaps[0]


def test_posed_support_equals_support_of_moved_vertices():
    gen = make_generator(5)
    body = random_body(gen, n=8, p=9.0)
    pose = random_pose((), gen)
    R = tg.quaternion_to_matrix(pose[3:])
    moved = tg.SupportGeometry(body.vertices @ R.T + pose[:3], 9.0,
                               center=R @ body.center + pose[:3])
    x = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(body.support(x, pose), moved.support(x))
    torch.testing.assert_close(body.support_point(x, pose), moved.support_point(x))
    torch.testing.assert_close(body.support_point_jacobian(x, pose),
                               moved.support_point_jacobian(x))
    # eq. 6: h_bar(q, x) = h(R^T x) + p(q).x  (about the growth centre)
    torch.testing.assert_close(body.support(x, pose),
                               body.support(x @ R) + x @ pose[:3])


def test_gradcheck_support_wrt_direction_vertices_p_and_pose():
    gen = make_generator(6)
    body = random_body(gen, n=7, p=5.0)
    V0 = body.vertices.detach().clone().requires_grad_()
    p0 = body.p.detach().clone().requires_grad_()
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    pose = random_pose((4,), gen).requires_grad_()

    def fn(V, p, x, pose):
        with torch.nn.utils.stateless._reparametrize_module(body, {"vertices": V, "p": p}):
            return body.support(x, pose), body.support_point(x, pose)

    assert gradcheck(fn, (V0, p0, x, pose))
    assert gradcheck(fn, (V0, p0, x, pose), check_forward_ad=True, check_backward_ad=False,
                     check_undefined_grad=False, check_batched_grad=False)


def test_gradients_finite_with_inactive_vertices():
    # many vertices have v.x < 0: max(., 0) must not leak NaN into d/dp or d/dV
    body = tg.SupportGeometry.box([1.0, 1.0, 1.0], p=2.5, learnable=True)
    x = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    body.support_point(x).sum().backward()
    assert torch.isfinite(body.vertices.grad).all() and torch.isfinite(body.p.grad)


def test_box_closed_form():
    body = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=10.0)
    x = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(body.support(x), 4 ** 0.1 * torch.tensor([0.5, 0.3, 0.2],
                                                                         dtype=torch.float64))
    torch.testing.assert_close(body.support_point(x), torch.diag(body.support(x)))


def test_constructors():
    assert tg.SupportGeometry.box([1, 2, 3], p=5.0).num_vertices == 8
    hexa = tg.SupportGeometry.prism(6, 0.5, 1.0, p=5.0)
    assert hexa.num_vertices == 12
    torch.testing.assert_close(hexa.vertices[:6, :2].norm(dim=-1),
                               torch.full((6,), 0.5, dtype=torch.float64))
    gen = make_generator(7)
    cube = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                        dtype=torch.float64)
    inner = 0.5 * (torch.rand(40, 3, generator=gen, dtype=torch.float64) - 0.5)
    body = tg.SupportGeometry.from_points(torch.cat((inner, cube)), p=6.0)
    assert body.num_vertices == 8
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    mbody = tg.SupportGeometry.from_mesh(mesh)  # within 0.5% of the box, p chosen for it
    assert mbody.num_vertices == 8 and 100 < float(mbody.p) < 200
    lo, hi = mbody.support_bounds
    top = float(mbody.support(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)))
    assert 0.25 * lo - 1e-12 <= top <= 0.25 * hi + 1e-12 and hi <= 1.005 + 1e-9
    with pytest.warns(UserWarning, match=r"outside the tolerance 0.005, with p=6.0"):
        tg.SupportGeometry.from_mesh(mesh, p=6.0)


def test_learnable_parameters_and_buffers():
    fixed = tg.SupportGeometry.box([1, 1, 1], p=8.0)
    assert not list(fixed.parameters())
    assert {n for n, _ in fixed.named_buffers()} == {"vertices", "p", "center"}
    learn = tg.SupportGeometry.box([1, 1, 1], p=8.0, learnable=True)
    names = {n for n, _ in learn.named_parameters()}
    assert names == {"vertices", "p"}
    assert isinstance(learn.p, torch.nn.Parameter) and float(learn.p.detach()) == 8.0
    learn.to(torch.float32)
    assert learn.vertices.dtype == torch.float32 and learn.center.dtype == torch.float32


def test_centroid_recentering():
    pts = torch.tensor([[x, y, z] for x in (1, 2) for y in (1, 2) for z in (1, 2)],
                       dtype=torch.float64)
    with pytest.raises(ValueError, match="center"):
        tg.SupportGeometry(pts, 5.0, center=None)  # the body-frame origin is outside
    body = tg.SupportGeometry(pts, 5.0)  # the centroid is the default
    torch.testing.assert_close(body.center, torch.full((3,), 1.5, dtype=torch.float64))
    body2 = tg.SupportGeometry(pts, 5.0, center=torch.tensor([1.2, 1.5, 1.5],
                                                             dtype=torch.float64))
    assert body2.support(torch.tensor([1.0, 0, 0], dtype=torch.float64)) > 1.9


@pytest.mark.parametrize("kwargs, match", [
    (dict(vertices=torch.ones(8, 3) + torch.randn(8, 3, generator=make_generator(0)),
          center=None), "inside"),
    (dict(p=2.0), "p must"),
    (dict(p=1.5), "p must"),
    (dict(p=float("nan")), "p must"),
    (dict(vertices=torch.tensor([[1.0, 0, 0]] * 3)), "at least 4"),
    (dict(vertices=torch.zeros(8, 2)), r"shape \(\.\.\., 3\)"),
    (dict(vertices=torch.zeros(2, 8, 3)), r"shape \(n, 3\)"),
    (dict(vertices=torch.ones(8, 3, dtype=torch.int64)), "dtype"),
    (dict(vertices=torch.ones(8, 3, dtype=torch.float16)), "dtype"),
    (dict(vertices=torch.full((8, 3), float("inf"))), "non-finite"),
    (dict(vertices=torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 2, 0]])),
     "3-D"),
    (dict(center="middle"), "center"),
    (dict(center=torch.zeros(2)), "center"),
])
def test_construction_errors(kwargs, match):
    args = dict(vertices=torch.tensor([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)
                                       for sz in (-1.0, 1.0)]), p=5.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        tg.SupportGeometry(args.pop("vertices"), args.pop("p"), **args)


def test_constructor_argument_errors():
    with pytest.raises(ValueError, match="half_extents"):
        tg.SupportGeometry.box([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="sides"):
        tg.SupportGeometry.prism(2, 1.0, 1.0)
    with pytest.raises(ValueError, match="radius"):
        tg.SupportGeometry.prism(5, 0.0, 1.0)
    with pytest.raises(TypeError, match="mesh"):
        tg.SupportGeometry.from_mesh(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="points"):
        tg.SupportGeometry.from_points(torch.zeros(5, 3, dtype=torch.float64))


def test_evaluation_errors():
    body = tg.SupportGeometry.box([1, 1, 1], p=5.0)
    with pytest.raises(ValueError, match="x must"):
        body.support(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="x has dtype"):
        body.support(torch.ones(3, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"x must have shape"):
        body.support(torch.ones(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="pose must have shape"):
        body.support(torch.ones(3, dtype=torch.float64), torch.ones(6, dtype=torch.float64))
    learn = tg.SupportGeometry.box([1, 1, 1], p=5.0, learnable=True)
    with torch.no_grad():
        learn.p.fill_(1.9)
    with pytest.raises(ValueError, match="p must stay > 2"):
        learn.support(torch.ones(3, dtype=torch.float64))


def test_compound_padding_is_exact():
    gen = make_generator(8)
    a = random_body(gen, n=5, p=7.0)
    b = random_body(gen, n=11, p=4.0)
    comp = tg.SupportCompound([a, b])
    V, p, c = comp.stacked()
    assert V.shape == (2, 11, 3) and p.shape == (2,) and c.shape == (2, 3)
    x = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    T = support_terms(V[0], p[0].reshape(1), x)
    torch.testing.assert_close(T.h + x @ c[0], a.support(x))
    torch.testing.assert_close(T.s + c[0], a.support_point(x))
    assert len(comp) == 2 and comp.num_pieces == 2
    with pytest.raises(ValueError, match="pieces"):
        tg.SupportCompound([])
    with pytest.raises(ValueError, match=r"pieces\[1\]"):
        tg.SupportCompound([a, "box"])
    with pytest.raises(ValueError, match="dtype"):
        tg.SupportCompound([a, b.to(torch.float32)])


def test_compound_from_meshes():
    meshes = [trimesh.creation.box(extents=(1, 1, 1)).apply_translation((k * 2.0, 0, 0))
              for k in range(3)]
    comp = tg.SupportCompound.from_meshes(meshes)
    assert comp.num_pieces == 3
    torch.testing.assert_close(comp.pieces[2].center,
                               torch.tensor([4.0, 0.0, 0.0], dtype=torch.float64))


def test_surface_points_lie_on_support_planes():
    body = tg.SupportGeometry.prism(5, 1.0, 0.5, p=12.0)
    pts = body.surface_points(500)
    d = tg.geometry.fibonacci_sphere(500)
    torch.testing.assert_close((pts * d).sum(-1), body.support(d))
    assert float(pts[:, 2].max()) <= 0.5 * 5 ** (1 / 12)
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert math.isclose(float(body.support(ez)), 0.5 * 5 ** (1 / 12), rel_tol=1e-12)


@pytest.mark.parametrize("unit", [1.0, 1000.0])  # metres and millimetres
def test_fit_polytope_scale_is_k_max_to_minus_one_over_2p(unit):
    """A box's facets have 4 vertices: vertices shrink by 4^(-1/2p) about the centre,
    whatever the units (the facet count once failed for offsets above 1)."""
    half = torch.tensor([0.02, 0.015, 0.05], dtype=torch.float64) * unit
    body = tg.SupportGeometry.fit_polytope(tg.SupportGeometry.box(half).vertices, 40.0)
    torch.testing.assert_close(body.vertices.abs().amax(0), half * 4 ** (-1 / 80))


def _exhaustive_bulge_bound(V, p, rtol, max_cells=200_000):
    """The branch and bound of ``_bulge_bound`` with every vertex in every cell (no
    candidate lists, no early exit): the reference the pruned one must match."""
    from torchgpe.geometry.support_geometry import _cell_corners, _cube_cells

    def evaluate(cells):
        X = _cell_corners(cells)
        c = X.mean(1)
        c = c / np.linalg.norm(c, axis=1, keepdims=True)
        Ac = c @ V.T
        r = np.maximum(Ac, 0) / Ac.max(1, keepdims=True)
        value = (r ** p).sum(1) ** (1 / p)
        A = X @ V.T
        ak = np.take_along_axis(A, Ac.argmax(1)[:, None, None].repeat(4, 1), 2)
        ok = (ak[:, :, 0] > 0).all(1)
        t = np.maximum((A / np.where(ak > 0, ak, 1.0)).max(1), 0.0)
        top = t.max(1, keepdims=True)
        return value, np.where(ok, top[:, 0] * ((t / top) ** p).sum(1) ** (1 / p), np.inf)

    cells, best, bound = _cube_cells(2), 1.0, 1.0
    while len(cells):
        value, upper = evaluate(cells)
        best = max(best, float(value.max()))
        split = upper > best * (1 + rtol)
        if (~split).any():
            bound = max(bound, float(upper[~split].max()))
        if 4 * int(split.sum()) > max_cells:
            return max(bound, float(upper[split].max()))
        cells = cells[split]
        um, vm = 0.5 * (cells[:, 1] + cells[:, 2]), 0.5 * (cells[:, 3] + cells[:, 4])
        cells = np.concatenate([np.stack((cells[:, 0], a0, a1, b0, b1), 1)
                                for a0, a1 in ((cells[:, 1], um), (um, cells[:, 2]))
                                for b0, b1 in ((cells[:, 3], vm), (vm, cells[:, 4]))])
    return bound


@pytest.mark.parametrize("body", ["box", "icosphere", "random"])
@pytest.mark.parametrize("p", [20.0, 139.0, 400.0])
def test_the_pruned_bulge_bound_matches_every_vertex_in_every_cell(body, p):
    import trimesh

    from torchgpe.geometry.support_geometry import _bulge_bound, _eq4

    rng = np.random.default_rng(0)
    V = {"box": trimesh.creation.box([1, 2, 3]).vertices,
         "icosphere": trimesh.creation.icosphere(2).vertices,
         "random": trimesh.Trimesh(rng.normal(size=(300, 3)) * [1, 2, 0.5]).convex_hull.vertices
         }[body]
    V = np.asarray(V, float) - np.asarray(V, float).mean(0)
    bound = _bulge_bound(V, p, 5e-4, 200_000)
    assert bound == pytest.approx(_exhaustive_bulge_bound(V, p, 5e-4), rel=1e-9)
    D = rng.normal(size=(20000, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    assert bound >= float((_eq4(V, D, p) / (D @ V.T).max(1)).max())  # an upper bound
    # giving up: a value above the threshold, returned as soon as one is found
    assert _bulge_bound(V, p, 5e-4, 200_000, give_up=1.0) > 1.0
