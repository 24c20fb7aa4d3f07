"""growth_distance: closed forms, properties, hard cases, derivatives and errors."""

import copy
import math

import pytest
import torch
from torch.autograd import gradcheck
from torch.func import jacfwd, jacrev

import torchgpe as tg
from _helpers import make_generator, random_body, random_pose, reference_path

F64 = torch.float64


def pose_at(x=0.0, y=0.0, z=0.0, q=(1.0, 0.0, 0.0, 0.0), dtype=F64):
    return torch.tensor([x, y, z, *q], dtype=dtype)


# ----------------------------------------------------------------------------- closed forms
@pytest.mark.parametrize("p", [3.0, 10.0, 40.0, 200.0])
def test_aligned_boxes_closed_form(p):
    a = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=p)
    D = torch.tensor([0.3, 1.0, 1.7411, 25.0], dtype=F64)
    pose_j = torch.zeros(4, 7, dtype=F64)
    pose_j[:, 0], pose_j[:, 3] = D, 1.0
    r = tg.growth_distance(a, pose_at(), a, pose_j)
    expect = D / (2 * 4 ** (1 / p) * 0.5)
    torch.testing.assert_close(r.sigma, expect, rtol=1e-10, atol=0)
    torch.testing.assert_close(r.normal, torch.tensor([1.0, 0, 0], dtype=F64).expand(4, 3),
                               rtol=0, atol=1e-8)
    torch.testing.assert_close(r.witness_i[:, 0], torch.full((4,), 0.5 * 4 ** (1 / p), dtype=F64))
    torch.testing.assert_close(r.point[:, 0], D / 2)
    assert r.converged.all()


def test_meeting_point_is_shared_by_both_grown_bodies():
    gen = make_generator(10)
    a, b = random_body(gen, n=9, p=6.0), random_body(gen, n=14, p=11.0, elongation=(2, 1, .5))
    pi, pj = random_pose((50,), gen), random_pose((50,), gen, offset=(0.5, 0.0, 0.0))
    r = tg.growth_distance(a, pi, b, pj)
    assert r.converged.all()
    ci = tg.pose_apply(pi, a.center.expand(50, 3))
    cj = tg.pose_apply(pj, b.center.expand(50, 3))
    s = r.sigma.unsqueeze(-1)
    torch.testing.assert_close(ci + s * (r.witness_i - ci), r.point)
    torch.testing.assert_close(cj + s * (r.witness_j - cj), r.point)
    # witness points are the support points in +/- normal (eq. 6)
    torch.testing.assert_close(r.witness_i, a.support_point(r.normal, pi))
    torch.testing.assert_close(r.witness_j, b.support_point(-r.normal, pj))


# ----------------------------------------------------------------------------- properties
def test_swap_symmetry():
    gen = make_generator(11)
    a, b = random_body(gen, n=8, p=5.0), random_body(gen, n=12, p=20.0, elongation=(3, 1, 1))
    pi, pj = random_pose((40,), gen), random_pose((40,), gen)
    r1 = tg.growth_distance(a, pi, b, pj)
    r2 = tg.growth_distance(b, pj, a, pi)
    assert r1.converged.all() and r2.converged.all()
    torch.testing.assert_close(r1.sigma, r2.sigma, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(r1.normal, -r2.normal, rtol=0, atol=1e-7)
    torch.testing.assert_close(r1.witness_i, r2.witness_j, rtol=0, atol=1e-7)
    torch.testing.assert_close(r1.point, r2.point, rtol=0, atol=1e-7)


def test_invariance_under_shared_rigid_motion():
    gen = make_generator(12)
    a, b = random_body(gen, n=10, p=7.0), random_body(gen, n=10, p=9.0)
    pi, pj = random_pose((30,), gen), random_pose((30,), gen)
    g = random_pose((30,), gen, scale=3.0)
    r1 = tg.growth_distance(a, pi, b, pj)
    r2 = tg.growth_distance(a, tg.pose_compose(g, pi), b, tg.pose_compose(g, pj))
    R = tg.quaternion_to_matrix(g[:, 3:])
    torch.testing.assert_close(r2.sigma, r1.sigma, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(r2.normal, (R @ r1.normal.unsqueeze(-1)).squeeze(-1),
                               rtol=0, atol=1e-7)
    torch.testing.assert_close(r2.point, tg.pose_apply(g, r1.point), rtol=0, atol=1e-7)


def test_sigma_scales_linearly_with_centre_distance():
    a = tg.SupportGeometry.prism(6, 0.3, 0.2, p=8.0)
    q = tg.random_quaternion((), generator=make_generator(13))
    d = torch.tensor([0.3, -0.2, 0.5], dtype=F64)
    pj = torch.stack([torch.cat((k * d, q)) for k in (1e-7, 1e-3, 1.0, 1e3)])
    r = tg.growth_distance(a, pose_at(), a, pj)
    assert r.converged.all()
    torch.testing.assert_close(r.sigma / r.sigma[2], torch.tensor([1e-7, 1e-3, 1, 1e3],
                                                                  dtype=F64), rtol=1e-9, atol=0)
    torch.testing.assert_close(r.normal, r.normal[2].expand(4, 3), rtol=0, atol=1e-8)


@pytest.mark.parametrize("shape_i, shape_j", [((), ()), ((1,), ()), ((20,), (20,)),
                                              ((3, 4), ()), ((3, 1), (4,))])
def test_batch_shapes_broadcast(shape_i, shape_j):
    gen = make_generator(14)
    a, b = random_body(gen, p=6.0), random_body(gen, p=6.0)
    pi = random_pose(shape_i, gen)
    pj = random_pose(shape_j, gen, offset=(1.0, 0, 0))
    r = tg.growth_distance(a, pi, b, pj)
    shape = torch.broadcast_shapes(shape_i, shape_j)
    assert r.sigma.shape == shape and r.normal.shape == shape + (3,)
    assert r.point.shape == shape + (3,) and r.converged.shape == shape
    assert r.iterations.dtype == torch.int64 and r.residual.shape == shape
    flat = tg.growth_distance(a, pi.expand(shape + (7,)).reshape(-1, 7), b,
                              pj.expand(shape + (7,)).reshape(-1, 7))
    torch.testing.assert_close(r.sigma.reshape(-1), flat.sigma)


def test_float32_matches_float64():
    gen = make_generator(15)
    a, b = random_body(gen, n=10, p=10.0), random_body(gen, n=10, p=10.0, elongation=(2, 1, 1))
    pi, pj = random_pose((200,), gen), random_pose((200,), gen)
    r64 = tg.growth_distance(a, pi, b, pj)
    r32 = tg.growth_distance(a.to(torch.float32), pi.float(), b.to(torch.float32), pj.float())
    assert r32.sigma.dtype == torch.float32
    assert r64.converged.all() and r32.converged.all()
    torch.testing.assert_close(r32.sigma.double(), r64.sigma, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(r32.normal.double(), r64.normal, rtol=0, atol=1e-3)


# ----------------------------------------------------------------------------- hard cases
def _hard_case(name, dtype):
    box = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=10.0).to(dtype)
    plate = tg.SupportGeometry.box([1.0, 1.0, 0.1], p=10.0).to(dtype)
    sharp = tg.SupportGeometry.prism(6, 0.4, 0.3, p=200.0).to(dtype)
    gen = make_generator(16)
    q = tg.random_quaternion((64,), generator=gen, dtype=dtype)
    dirs = torch.randn(64, 3, generator=gen, dtype=dtype)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    if name == "touching":  # rescale the distance so that sigma = 1 exactly
        r = tg.growth_distance(box, pose_at(dtype=dtype), box, torch.cat((dirs, q), -1))
        return box, box, torch.cat((dirs / r.sigma.unsqueeze(-1), q), -1), 1.0
    # near-coincident: well above the dtype's "degenerate" threshold, far below body size
    near = 1e-9 if dtype == F64 else 1e-4
    scale = {"deep": 0.02, "far": 500.0, "plates": 1.0, "high_p": 1.0, "near_coincident": near}
    geom = {"plates": plate, "high_p": sharp}.get(name, box)
    return geom, geom, torch.cat((scale[name] * dirs, q), -1), None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["touching", "deep", "far", "plates", "high_p",
                                  "near_coincident"])
def test_hard_cases_converge_or_say_so(name, dtype):
    gi, gj, pj, sigma_expected = _hard_case(name, dtype)
    r = tg.growth_distance(gi, pose_at(dtype=dtype), gj, pj)
    ok = r.converged
    assert torch.isfinite(r.sigma).all() and torch.isfinite(r.normal).all()
    assert ok.float().mean() >= (0.95 if dtype == torch.float32 else 1.0), ok.float().mean()
    # every element reported converged is right: compare with a float64 solve
    ref = tg.growth_distance(gi.to(F64), pose_at(), gj.to(F64), pj.to(F64))
    torch.testing.assert_close(r.sigma[ok].double(), ref.sigma[ok],
                               rtol=1e-4 if dtype == torch.float32 else 1e-9, atol=0)
    if sigma_expected is not None and dtype == F64:
        torch.testing.assert_close(r.sigma, torch.full_like(r.sigma, sigma_expected))


@pytest.mark.parametrize("name", ["touching", "deep", "far", "plates", "high_p",
                                  "near_coincident"])
def test_hard_cases_match_the_independent_reference(name):
    """The float64 hard cases against the cvxpy dual program (tests/_reference.py), which
    never calls the Newton solver: sigma and the normal on 8 of the 64 poses each. sigma
    is positively homogeneous in the centre offset, so the reference solves the unit
    offset and is scaled (Clarabel's absolute tolerances cannot resolve 1e-9 or 500)."""
    import numpy as np

    from _reference import reference_growth_distance

    gi, gj, pj, _ = _hard_case(name, F64)
    r = tg.growth_distance(gi, pose_at(), gj, pj)
    Vi, Vj = gi.centered_vertices.detach().numpy(), gj.centered_vertices.detach().numpy()
    p_i, p_j = float(gi.p), float(gj.p)
    for k in range(0, 64, 8):
        offset = pj[k, :3].numpy()
        dist = float(np.linalg.norm(offset))
        Rj = tg.quaternion_to_matrix(pj[k, 3:]).numpy()
        ref = reference_growth_distance(Vi, p_i, np.eye(3), np.zeros(3), Vj, p_j, Rj,
                                        offset / dist)
        assert bool(r.converged[k])
        assert float(r.sigma[k]) == pytest.approx(dist * ref["sigma"], rel=1e-7)
        np.testing.assert_allclose(r.normal[k].numpy(), ref["normal"], rtol=0, atol=1e-5)


def test_flat_plates_ten_to_one_face_contact():
    plate = tg.SupportGeometry.box([1.0, 1.0, 0.1], p=20.0)
    off = tg.growth_distance(plate, pose_at(), plate, pose_at(0.3, -0.2, 0.25))
    assert off.converged and float(off.normal[2]) > 0.999  # nearly flat faces
    r = tg.growth_distance(plate, pose_at(), plate, pose_at(0.0, 0.0, 0.25))
    assert r.converged
    torch.testing.assert_close(r.normal, torch.tensor([0, 0, 1.0], dtype=F64), rtol=0, atol=1e-6)
    torch.testing.assert_close(r.sigma, torch.tensor(0.25 / (2 * 0.1 * 4 ** (1 / 20)),
                                                     dtype=F64))


def test_coincident_centres_are_flagged_with_finite_gradients():
    a = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=10.0, learnable=True)
    pj = pose_at().requires_grad_()
    r = tg.growth_distance(a, pose_at(), a, pj)
    assert not r.converged and float(r.sigma.detach()) == 0.0
    (r.sigma + r.point.sum() + r.witness_i.sum()).backward()
    assert torch.isfinite(pj.grad).all() and torch.isfinite(a.vertices.grad).all()


def test_iteration_cap_reports_non_convergence_without_nan():
    sharp = tg.SupportGeometry.prism(6, 0.4, 0.3, p=200.0)
    gen = make_generator(17)
    pj = random_pose((64,), gen)
    r = tg.growth_distance(sharp, pose_at(), sharp, pj, max_iterations=1)
    assert (~r.converged).any()
    assert torch.isfinite(r.sigma).all() and torch.isfinite(r.residual).all()
    bad = ~r.converged
    assert (r.residual[bad] > tg._validation.tolerance(F64, "residual")).all()


def test_warm_start_cuts_iterations():
    gen = make_generator(18)
    a, b = random_body(gen, p=12.0), random_body(gen, p=12.0)
    pi, pj = random_pose((100,), gen), random_pose((100,), gen)
    r = tg.growth_distance(a, pi, b, pj)
    warm = tg.growth_distance(a, pi, b, pj, initial_normal=r.normal)
    torch.testing.assert_close(warm.sigma, r.sigma)
    assert warm.iterations.float().mean() < 1.0


def test_stale_warm_start_on_the_wrong_side_still_converges():
    """A warm normal pointing from j to i (as after a large move) used to freeze Newton."""
    gen = make_generator(21)
    a, b = random_body(gen, p=12.0), random_body(gen, p=40.0)
    pi, pj = random_pose((50,), gen), random_pose((50,), gen)
    r = tg.growth_distance(a, pi, b, pj)
    ci, cj = tg.pose_apply(pi, a.center), tg.pose_apply(pj, b.center)
    backwards = torch.nn.functional.normalize(ci - cj, dim=-1)  # from j to i: no t > 0 there
    stale = tg.growth_distance(a, pi, b, pj, initial_normal=backwards)
    assert bool(stale.converged.all())
    # restarted at -d, not rescued by the p-continuation: every element within the direct
    # budget (33 iterations on average before the restart, 11 with it; a cold start, from
    # the sharp hulls' normal, takes about 5)
    from torchgpe.contact._solver import _DIRECT_BUDGET

    assert int(stale.iterations.max()) < _DIRECT_BUDGET
    assert float(stale.iterations.float().mean()) < 15
    torch.testing.assert_close(stale.sigma, r.sigma)


# ----------------------------------------------------------------------------- compounds
def test_compound_pairs_in_one_call_match_piecewise_calls():
    gen = make_generator(19)
    pieces_a = [random_body(gen, n=n, p=p) for n, p in ((5, 6.0), (9, 8.0))]
    pieces_b = [random_body(gen, n=n, p=p) for n, p in ((7, 4.0), (12, 10.0), (6, 30.0))]
    for k, pc in enumerate(pieces_b):  # spread the pieces out
        with torch.no_grad():
            pc.vertices += torch.tensor([1.5 * k, 0.0, 0.0], dtype=F64)
            pc.center += torch.tensor([1.5 * k, 0.0, 0.0], dtype=F64)
    A, Bc = tg.SupportCompound(pieces_a), tg.SupportCompound(pieces_b)
    pi, pj = random_pose((4,), gen), random_pose((4,), gen, offset=(2.0, 0, 0))
    r = tg.growth_distance(A, pi, Bc, pj)
    assert r.sigma.shape == (4, 2, 3) and r.normal.shape == (4, 2, 3, 3)
    for a_k, pa in enumerate(pieces_a):
        for b_k, pb in enumerate(pieces_b):
            rk = tg.growth_distance(pa, pi, pb, pj)
            torch.testing.assert_close(r.sigma[:, a_k, b_k], rk.sigma)
            torch.testing.assert_close(r.witness_j[:, a_k, b_k], rk.witness_j)
    mixed = tg.growth_distance(pieces_a[0], pi, Bc, pj)
    assert mixed.sigma.shape == (4, 3)
    torch.testing.assert_close(mixed.sigma, r.sigma[:, 0])


# ----------------------------------------------------------------------------- derivatives
def _functional(geom_i, geom_j, fields=("sigma", "normal", "point", "witness_i", "witness_j")):
    """Growth distance as a function of (pose_i, pose_j, V_i, p_i, V_j, p_j)."""
    def fn(pose_i, pose_j, V_i, p_i, V_j, p_j):
        with torch.nn.utils.stateless._reparametrize_module(geom_i, {"vertices": V_i, "p": p_i}), \
                torch.nn.utils.stateless._reparametrize_module(geom_j, {"vertices": V_j, "p": p_j}):
            r = tg.growth_distance(geom_i, pose_i, geom_j, pose_j)
        return tuple(getattr(r, f) for f in fields)
    return fn


def _inputs(geom_i, geom_j, pose_i, pose_j):
    return tuple(t.detach().clone().requires_grad_() for t in
                 (pose_i, pose_j, geom_i.vertices, geom_i.p, geom_j.vertices, geom_j.p))


@pytest.mark.parametrize("case", ["separated", "penetrating", "elongated_high_p"])
def test_gradcheck_reverse_and_forward(case):
    gen = make_generator(20)
    if case == "elongated_high_p":
        a = random_body(gen, n=8, p=30.0, elongation=(4.0, 1.0, 0.5))
        b = tg.SupportGeometry.prism(5, 0.5, 0.3, p=25.0)
        pi, pj = random_pose((2,), gen, scale=0.2), random_pose((2,), gen, offset=(3.0, 0, 0))
    else:
        a, b = random_body(gen, n=7, p=5.0), tg.SupportGeometry.box([0.4, 0.3, 0.2], p=8.0)
        off = (2.5, 0, 0) if case == "separated" else (0.4, 0, 0)
        pi, pj = random_pose((3,), gen, scale=0.1), random_pose((3,), gen, scale=0.1, offset=off)
    fn = _functional(a, b)
    inputs = _inputs(a, b, pi, pj)
    assert all(fn(*inputs)[0].detach() > 0)
    fast = case == "elongated_high_p"  # random projections: the full Jacobian is slow here
    assert gradcheck(fn, inputs, atol=1e-6, rtol=1e-4, fast_mode=fast)
    assert gradcheck(fn, inputs, atol=1e-6, rtol=1e-4, check_forward_ad=True,
                     check_backward_ad=False, check_undefined_grad=False,
                     check_batched_grad=False, fast_mode=fast)


def test_gradcheck_compounds():
    gen = make_generator(21)
    A = tg.SupportCompound([random_body(gen, n=5, p=6.0), random_body(gen, n=8, p=9.0)])
    b = tg.SupportGeometry.box([0.3, 0.3, 0.3], p=7.0, learnable=True)
    with torch.no_grad():
        A.pieces[1].vertices += torch.tensor([0.0, 1.2, 0.0], dtype=F64)
        A.pieces[1].center += torch.tensor([0.0, 1.2, 0.0], dtype=F64)
    pj = random_pose((2,), gen, scale=0.1, offset=(2.0, 0.5, 0.0)).requires_grad_()
    V0 = A.pieces[0].vertices.detach().clone().requires_grad_()
    pose_i = random_pose((2,), gen, scale=0.1).requires_grad_()

    def fn(pose_i, pose_j, V0):
        with torch.nn.utils.stateless._reparametrize_module(A, {"pieces.0.vertices": V0}):
            r = tg.growth_distance(A, pose_i, b, pose_j)
        return r.sigma, r.normal, r.witness_i
    assert gradcheck(fn, (pose_i, pj, V0), atol=1e-6, rtol=1e-4)
    assert gradcheck(fn, (pose_i, pj, V0), atol=1e-6, rtol=1e-4, check_forward_ad=True,
                     check_backward_ad=False, check_undefined_grad=False,
                     check_batched_grad=False)


def test_implicit_backward_matches_unrolled_newton():
    """The IFT gradient equals autograd through a plain Newton solve of eq. 7."""
    gen = make_generator(22)
    a = random_body(gen, n=8, p=4.0, learnable=True)
    b = random_body(gen, n=10, p=5.0, learnable=True)
    pi, pj = random_pose((), gen, scale=0.1), random_pose((), gen, offset=(1.5, 0, 0))
    pj = pj.requires_grad_()
    r = tg.growth_distance(a, pi, b, pj)
    gi = torch.autograd.grad(r.sigma, [pj, a.vertices, b.p])

    ci = tg.pose_apply(pi, a.center)
    cj = tg.pose_apply(pj, b.center)
    Ri, Rj = tg.quaternion_to_matrix(pi[3:]), tg.quaternion_to_matrix(pj[3:])

    def F(z):
        x, sig = z[:3], z[3]
        y = Ri @ (a.support_point(Ri.T @ x) - a.center) - Rj @ (b.support_point(-Rj.T @ x) - b.center)
        return torch.cat((sig * y + (ci - cj), (x @ x - 1).reshape(1)))

    z = torch.cat(((cj - ci).detach() / (cj - ci).detach().norm(), torch.ones(1, dtype=F64)))
    for _ in range(30):  # differentiable Newton iterations, autograd all the way
        J = torch.autograd.functional.jacobian(F, z, create_graph=True)
        z = z - torch.linalg.solve(J, F(z))
    torch.testing.assert_close(z[3].detach(), r.sigma.detach(), rtol=1e-10, atol=0)
    gu = torch.autograd.grad(z[3], [pj, a.vertices, b.p])
    for g1, g2 in zip(gi, gu):
        torch.testing.assert_close(g1, g2, rtol=1e-7, atol=1e-9)


def test_jacfwd_matches_jacrev_for_a_pose_parameter():
    gen = make_generator(23)
    a, b = random_body(gen, p=8.0), random_body(gen, p=8.0)
    base_i, pj = random_pose((), gen, scale=0.1), random_pose((5,), gen, offset=(1.2, 0, 0))

    def fn(xi):  # a 3-DoF planar offset of body i
        q = tg.axis_angle_to_quaternion(torch.stack((xi[2] * 0, xi[2] * 0, xi[2])))
        pose_i = tg.pose_compose(base_i, torch.cat((xi[:2], xi[:1] * 0, q)))
        r = tg.growth_distance(a, pose_i, b, pj)
        return torch.cat((r.sigma, r.point.reshape(-1)))

    xi = torch.tensor([0.01, -0.02, 0.1], dtype=F64)
    torch.testing.assert_close(jacfwd(fn)(xi), jacrev(fn)(xi), rtol=1e-9, atol=1e-12)


def test_gradients_reach_learnable_geometry_through_every_field():
    gen = make_generator(24)
    a = random_body(gen, p=6.0, learnable=True)
    b = tg.SupportGeometry.box([0.3, 0.3, 0.3], p=9.0, learnable=True)
    pj = random_pose((8,), gen, offset=(1.5, 0, 0))
    for field in ("sigma", "normal", "point", "witness_i", "witness_j"):
        a.zero_grad(), b.zero_grad()
        r = tg.growth_distance(a, random_pose((8,), make_generator(1), scale=0.1), b, pj)
        getattr(r, field).pow(2).sum().backward()
        for t in (a.vertices, a.p, b.vertices, b.p):
            assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- errors
def test_input_errors():
    a = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=10.0)
    ok = pose_at(1.0)
    with pytest.raises(ValueError, match="geom_i must be"):
        tg.growth_distance("box", ok, a, ok)
    with pytest.raises(ValueError, match=r"pose_j must have shape \(\.\.\., 7\)"):
        tg.growth_distance(a, ok, a, torch.zeros(6, dtype=F64))
    with pytest.raises(ValueError, match="pose_i has dtype"):
        tg.growth_distance(a, ok.float(), a, ok)
    with pytest.raises(ValueError, match="geom_j has dtype"):
        tg.growth_distance(a, ok, copy.deepcopy(a).to(torch.float32), ok)
    with pytest.raises(ValueError, match="pose_i must have dtype"):
        tg.growth_distance(a, ok.half(), a, ok)
    with pytest.raises(ValueError, match="zero quaternion"):
        tg.growth_distance(a, ok, a, torch.zeros(7, dtype=F64))
    with pytest.raises(ValueError, match="non-finite"):
        tg.growth_distance(a, ok, a, torch.full((7,), math.nan, dtype=F64))
    with pytest.raises(ValueError, match="pose_i must be a torch.Tensor"):
        tg.growth_distance(a, [0, 0, 0, 1, 0, 0, 0], a, ok)
    with pytest.raises(ValueError, match="max_iterations"):
        tg.growth_distance(a, ok, a, pose_at(), max_iterations=0)
    with pytest.raises(ValueError, match="tol"):
        tg.growth_distance(a, ok, a, pose_at(), tol=-1.0)
    with pytest.raises(ValueError, match="initial_normal"):
        tg.growth_distance(a, ok, a, pose_at(), initial_normal=torch.ones(2, 3, 3, dtype=F64))
    with pytest.raises(ValueError, match="do not broadcast"):
        tg.growth_distance(a, ok.expand(3, 7), a, ok.expand(4, 7))


def test_float32_presolve_of_large_float64_batches_is_exact(monkeypatch):
    import importlib
    solver = importlib.import_module("torchgpe.contact._solver")
    gen = make_generator(25)
    a, b = random_body(gen, n=9, p=12.0), random_body(gen, n=11, p=30.0, elongation=(2, 1, 1))
    n = solver._FLOAT32_PRESOLVE_MIN_BATCH
    pi, pj = random_pose((n,), gen), random_pose((n,), gen)
    with reference_path():  # the presolve is the PyTorch path's (the kernel has none)
        with_presolve = tg.growth_distance(a, pi, b, pj)
        monkeypatch.setattr(solver, "_FLOAT32_PRESOLVE_MIN_BATCH", 10 ** 9)
        direct = tg.growth_distance(a, pi, b, pj)
    assert with_presolve.converged.all() and direct.converged.all()
    torch.testing.assert_close(with_presolve.sigma, direct.sigma, rtol=1e-11, atol=0)
    torch.testing.assert_close(with_presolve.normal, direct.normal, rtol=0, atol=1e-9)
    assert (with_presolve.residual <= 1e-12).all()


def test_vmap_matches_the_batched_call():
    from torch.func import vmap
    gen = make_generator(26)
    a, b = random_body(gen, p=7.0), random_body(gen, p=9.0)
    pi, pj = random_pose((6,), gen), random_pose((6,), gen, offset=(1.0, 0, 0))
    batched = tg.growth_distance(a, pi, b, pj)
    mapped = vmap(lambda x, y: tg.growth_distance(a, x, b, y).sigma)(pi, pj)
    torch.testing.assert_close(mapped, batched.sigma)
    grads = vmap(torch.func.grad(lambda y: tg.growth_distance(a, pi[0], b, y).sigma))(pj)
    pj_r = pj.clone().requires_grad_()
    (ref,) = torch.autograd.grad(tg.growth_distance(a, pi[0], b, pj_r).sigma.sum(), pj_r)
    torch.testing.assert_close(grads, ref)


@pytest.mark.parametrize("dtype, scales", [(torch.float64, (1e-300, 1e-170, 1e-160, 1e155, 1e300)),
                                           (torch.float32, (1e-30, 1e20, 1e30))])
def test_quaternions_of_any_scale(dtype, scales):
    """Quaternions need not be unit: every finite nonzero scale gives the unit one's result
    (normalised by the largest component first), on every path, with finite gradients."""
    from _helpers import reference_path

    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0).to(dtype)
    hexa = tg.SupportGeometry.box([0.04, 0.04, 0.04], p=20.0).to(dtype)
    pi = torch.tensor([[0.1, 0.02, 0.0, 0.9, 0.1, 0.2, 0.3]] * 2, dtype=dtype)
    pj = tg.identity_pose(dtype=dtype)
    ref = tg.growth_distance(box, pi, hexa, pj)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for s in scales:
        q = pi.clone()
        q[:, 3:] *= s
        for ctx in (torch.no_grad, reference_path):
            with ctx():
                r = tg.growth_distance(box, q, hexa, pj)
            assert bool(r.converged.all())
            torch.testing.assert_close(r.sigma, ref.sigma, rtol=tol, atol=tol)
            torch.testing.assert_close(r.normal, ref.normal, rtol=tol, atol=tol)
        qg = q.clone().requires_grad_()
        (g,) = torch.autograd.grad(tg.growth_distance(box, qg, hexa, pj).sigma.sum(), qg)
        assert bool(torch.isfinite(g).all())
        R = tg.quaternion_to_matrix(q[:, 3:])
        torch.testing.assert_close(R, tg.quaternion_to_matrix(pi[:, 3:]), rtol=tol, atol=tol)
