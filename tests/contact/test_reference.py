"""growth_distance against independent references: a cvxpy convex program and an LP."""

import numpy as np
import pytest
import torch

import torchgpe as tg
from _helpers import make_generator, random_body, random_pose
from _reference import np_support, polytope_growth_distance, reference_growth_distance

F64 = torch.float64


def _np(t):
    return t.detach().double().numpy()


def _case(seed, p_i, p_j, elongated):
    gen = make_generator(seed)
    el = (5.0, 1.0, 0.4) if elongated else (1.0, 1.0, 1.0)
    a = random_body(gen, n=6 + seed % 7, p=p_i, elongation=el, learnable=True)
    b = random_body(gen, n=5 + seed % 5, p=p_j, learnable=True)
    # separated, touching-ish and penetrating configurations
    pi = random_pose((), gen, scale=0.3)
    pj = random_pose((), gen, scale=0.3, offset=(float(0.5 + 3.0 * (seed % 4) / 3), 0, 0))
    return a, b, pi, pj


CASES = [(seed, p_i, p_j, seed % 3 == 0) for seed, (p_i, p_j) in
         enumerate([(3, 3), (5, 10), (10, 10), (20, 5), (40, 40), (3, 40), (8, 20), (40, 10)] * 3)]


@pytest.mark.parametrize("seed, p_i, p_j, elongated", CASES)
def test_matches_cvxpy_reference(seed, p_i, p_j, elongated):
    a, b, pi, pj = _case(seed, float(p_i), float(p_j), elongated)
    pj = pj.requires_grad_()
    pi = pi.requires_grad_()
    r = tg.growth_distance(a, pi, b, pj)
    assert r.converged
    Ri, Rj = tg.quaternion_to_matrix(pi[3:]), tg.quaternion_to_matrix(pj[3:])
    ci, cj = tg.pose_apply(pi, a.center), tg.pose_apply(pj, b.center)
    ref = reference_growth_distance(_np(a.centered_vertices), p_i, _np(Ri), _np(ci),
                                    _np(b.centered_vertices), p_j, _np(Rj), _np(cj))
    np.testing.assert_allclose(float(r.sigma.detach()), ref["sigma"], rtol=2e-6)
    np.testing.assert_allclose(_np(r.normal), ref["normal"], atol=2e-5)
    # witness points amplify normal errors by ds/dx (large on elongated, sharp bodies), and
    # the reference's normal is the less accurate one: ours attains the larger dual value
    # e.n / h_K(n) of the program that sigma maximises
    e = _np(cj - ci)

    def dual_value(n):
        hi = np_support(_np(a.centered_vertices), p_i, _np(Ri).T @ n)[0]
        hj = np_support(_np(b.centered_vertices), p_j, -_np(Rj).T @ n)[0]
        return e @ n / (hi + hj)
    assert dual_value(_np(r.normal)) >= dual_value(ref["normal"]) - 1e-12
    # the reference (Clarabel) is accurate relative to the bodies' size
    scale = max(1.0, float(np.abs(ref["witness_j"]).max()), float(np.abs(ref["witness_i"]).max()))
    w_tol = (1e-4 if elongated else 2e-5) * scale
    np.testing.assert_allclose(_np(r.witness_i), ref["witness_i"], atol=w_tol)
    np.testing.assert_allclose(_np(r.witness_j), ref["witness_j"], atol=w_tol)
    # gradients by the envelope theorem (no Newton, no IFT in the reference)
    gpi, gpj = torch.autograd.grad(r.sigma, [pi, pj], retain_graph=True)
    np.testing.assert_allclose(_np(gpj[:3]), ref["d_cj"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(_np(gpi[:3]), ref["d_ci"], rtol=1e-4, atol=1e-5)
    gVi, gp_i, gVj, gp_j = torch.autograd.grad(r.sigma, [a.vertices, a.p, b.vertices, b.p])
    scale = np.abs(ref["d_Vi"]).max()
    np.testing.assert_allclose(_np(gVi), ref["d_Vi"], atol=1e-4 * scale)
    np.testing.assert_allclose(_np(gVj), ref["d_Vj"], atol=1e-4 * np.abs(ref["d_Vj"]).max())
    np.testing.assert_allclose(float(gp_i), ref["d_pi"], rtol=1e-3, atol=1e-8)
    np.testing.assert_allclose(float(gp_j), ref["d_pj"], rtol=1e-3, atol=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_converges_to_sharp_polytope_lp(seed):
    gen = make_generator(100 + seed)
    pts_a = torch.randn(8, 3, generator=gen, dtype=F64) * torch.tensor([2.0, 1.0, 0.5], dtype=F64)
    pts_b = torch.randn(10, 3, generator=gen, dtype=F64)
    pi, pj = random_pose((), gen, scale=0.2), random_pose((), gen, offset=(2.5, 0.0, 0.0))
    body = lambda pts, p: tg.SupportGeometry.from_points(pts, p, center="centroid")  # noqa: E731
    a0, b0 = body(pts_a, 4.0), body(pts_b, 4.0)
    Ri, Rj = tg.quaternion_to_matrix(pi[3:]), tg.quaternion_to_matrix(pj[3:])
    ci, cj = tg.pose_apply(pi, a0.center), tg.pose_apply(pj, b0.center)
    sharp = polytope_growth_distance(_np(a0.centered_vertices), _np(Ri), _np(ci),
                                     _np(b0.centered_vertices), _np(Rj), _np(cj))
    n_max = max(a0.num_vertices, b0.num_vertices)
    errors = []
    for p in (4.0, 16.0, 64.0, 256.0):
        r = tg.growth_distance(body(pts_a, p), pi, body(pts_b, p), pj)
        assert r.converged
        s = float(r.sigma)
        # smoothed bodies contain the polytopes and are within n^(1/p) of them
        assert sharp * n_max ** (-1 / p) - 1e-9 <= s <= sharp + 1e-9
        errors.append(sharp - s)
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 0.02 * sharp


def test_polytope_start_is_the_sharp_hulls_growth_distance_normal():
    """The cold start's normal is the face normal of the sharp hulls' growth distance,
    checked against an independent LP: with M the Minkowski difference of the two vertex
    sets (world frame), ``min sum(w) s.t. M^T w = c_j - c_i, w >= 0`` is the sharp growth
    distance, and its dual ``max d.y s.t. m_k.y <= 1`` is the outward normal (unique at
    generic poses)."""
    from scipy.optimize import linprog

    from torchgpe.contact._solver import polytope_guess

    gen = make_generator(31)
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
    hexa = tg.SupportGeometry.prism(6, 0.03, 0.04, p=20.0)
    n = 40
    pi, pj = random_pose((n,), gen), random_pose((n,), gen)
    pj = torch.cat((pi[:, :3] + 0.1 * torch.nn.functional.normalize(
        torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1), pj[:, 3:]), -1)
    R_i, R_j = tg.quaternion_to_matrix(pi[:, 3:]), tg.quaternion_to_matrix(pj[:, 3:])
    c_i = pi[:, :3] + (R_i @ box.center.unsqueeze(-1)).squeeze(-1)
    c_j = pj[:, :3] + (R_j @ hexa.center.unsqueeze(-1)).squeeze(-1)
    dhat = torch.nn.functional.normalize(c_i - c_j, dim=-1)
    V_i, V_j = box.centered_vertices.detach(), hexa.centered_vertices.detach()
    x, found = polytope_guess(dhat, R_i, V_i, R_j, V_j)
    assert bool(found.all())
    for k in range(n):
        A = (R_i[k] @ V_i.T).T.numpy()
        B = (R_j[k] @ V_j.T).T.numpy()
        M = (A[:, None, :] - B[None, :, :]).reshape(-1, 3)
        d = (c_j[k] - c_i[k]).numpy()
        lp = linprog(c=-d, A_ub=M, b_ub=np.ones(len(M)), bounds=[(None, None)] * 3,
                     method="highs")
        assert lp.status == 0
        y = lp.x / np.linalg.norm(lp.x)
        assert np.degrees(np.arccos(np.clip(float(y @ x[k].numpy()), -1, 1))) < 1e-5, k
